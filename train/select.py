"""Pick the controller of a training run by validation, not by the test episodes.

A run writes every seed's online network at every checkpoint to ``RUN/snapshots/`` (see
:mod:`train.run`). This evaluates each snapshot on ``episodes`` validation episodes of the
training scenario (3-way), from ``VALIDATION_SEED``, a root that neither training
(``key(config.seed)``, small integers) nor the Table V test episodes
(:data:`train.evaluate.EVAL_SEED`) use, so choosing among snapshots never looks at the test
episodes and the unseen 4-way intersection stays unseen. Each snapshot is scored

    score = success - collision_weight * (1 - collision_free)

(``--min-env-steps N`` skips the snapshots of fewer env steps.)

(a collision counts ``collision_weight`` times as much as a time-out; default 3). With
``--rescore-top K`` the K best are evaluated again on ``--rescore-episodes`` (default 1000)
validation episodes (the first ``episodes`` of them are the same ones) and the best of those
scores wins, since the best of many snapshots on a few hundred episodes overstates its own
score (selection bias). The winner is copied to ``RUN/selected.msgpack`` (and
``--export PATH``); every snapshot's figures go to ``RUN/selection.json``.

Command line::

    python -m train.select RUN [--episodes 200] [--collision-weight 3] [--export PATH]
                               [--rescore-top K] [--rescore-episodes 1000]
                               [--min-env-steps N]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

from crowdsim.atomic import write_text

VALIDATION_SEED = 2_000_029
SCENARIO = "intersection-3way"
# Root of the town validation runs: run r of traversal t starts from fold_in(fold_in(key(S),
# t), r) as in the experiment, with S not the experiment's seed 0 nor train.diagnose's.
TOWN_VALIDATION_SEED = 3_000_017


def validate_town(path: str | Path, runs: int, seed: int = TOWN_VALIDATION_SEED,
                  chunk_size: int = 1024) -> dict:
    """The controller at `path` driving `runs` Monte Carlo runs of each of the town's 147
    traversals from `seed`: ``{"town_runs", "town_collision_runs", "town_collisions",
    "town_timeouts", "town_mean_duration_s", "town_collision_free"}`` and the Wilson 95%
    interval of the collision-free fraction (``town_collision_free_low``/``_high``, %)."""
    import numpy as np

    import crowdsim
    from crowdsim.evaluate import wilson_interval_pct
    from train.driver import make_dqn_driver

    town = crowdsim.load_town()
    sim = crowdsim.simulate_traversals(jax.random.key(seed), town, crowdsim.traversal_grid(town),
                                       runs, driver=make_dqn_driver(path),
                                       chunk_size=chunk_size)
    n = int(sim.collisions.size)
    hit = int(np.sum(sim.collisions > 0))
    lo, hi = wilson_interval_pct(n - hit, n)
    return {"town_runs": n, "town_collision_runs": hit,
            "town_collisions": int(np.sum(sim.collisions)),
            "town_timeouts": int(np.sum(sim.stalled)),
            "town_mean_duration_s": float(np.mean(sim.duration_s)),
            "town_collision_free": (n - hit) / n,
            "town_collision_free_low": lo, "town_collision_free_high": hi}


def score(fig: dict, collision_weight: float) -> float:
    """Validation score of a snapshot's figures (fractions): higher is better."""
    return fig["success"] - collision_weight * (1.0 - fig["collision_free"])


def snapshots(run_dir: str | Path) -> list[Path]:
    """The run's snapshot controllers, oldest first."""
    found = sorted((Path(run_dir) / "snapshots").glob("iter*_seed*.msgpack"))
    if not found:
        raise FileNotFoundError(f"run: no snapshots in {Path(run_dir) / 'snapshots'} (train "
                                f"with --checkpoint-every-chunks > 0)")
    return found


def _env_steps(path: Path) -> int:
    """The env steps a snapshot's description records (0 when it records none)."""
    return int(json.loads(path.with_suffix(".json").read_text()).get("env_steps") or 0)


def select(run_dir: str | Path, episodes: int = 200, collision_weight: float = 3.0,
           export: str | Path | None = None, progress: bool = True, rescore_top: int = 0,
           rescore_episodes: int = 1000, min_env_steps: int = 0, town_runs: int = 0) -> dict:
    """Evaluate every snapshot of `run_dir` on the validation episodes; keep the best.

    With ``rescore_top = K > 0`` the K best are evaluated again on ``rescore_episodes``
    episodes and the best of those is kept. With ``town_runs = R > 0`` the finalists (the K
    re-scored, or every snapshot) also drive R validation runs of each town traversal
    (:func:`validate_town`), and their score loses ``collision_weight`` x the fraction of
    those runs with a collision. Returns ``{"best": path, "rows": [{"snapshot", "score",
    figures..., and for re-scored rows "rescore": {"score", figures...}}, ...]}`` (also
    written to ``RUN/selection.json``).
    """
    for name, v in (("episodes", episodes), ("rescore_episodes", rescore_episodes)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name}: must be a positive integer (got {v!r})")
    if not isinstance(rescore_top, int) or isinstance(rescore_top, bool) or rescore_top < 0:
        raise ValueError(f"rescore_top: must be a non-negative integer (got {rescore_top!r})")
    if not collision_weight >= 0:
        raise ValueError(f"collision_weight: must be >= 0 (got {collision_weight!r})")
    for name, v in (("min_env_steps", min_env_steps), ("town_runs", town_runs)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            raise ValueError(f"{name}: must be a non-negative integer (got {v!r})")
    import crowdsim
    from train.controller import copy_controller, load_controller
    from train.evaluate import evaluate_controller, figures

    paths = snapshots(run_dir)
    env, params = crowdsim.make(SCENARIO)
    from tqdm import tqdm

    def validate(path, n):
        ctrl = load_controller(path)
        fig = figures(evaluate_controller(ctrl, env, params, jax.random.key(VALIDATION_SEED), n))
        return ctrl, {"score": score(fig, collision_weight), **fig}

    rows = []
    if min_env_steps:
        paths = [p for p in paths if _env_steps(p) >= min_env_steps]
        if not paths:
            raise ValueError(f"min_env_steps: no snapshot of {run_dir} has {min_env_steps} "
                             f"env steps or more")
    for path in tqdm(paths, desc="select", unit="snapshot", disable=not progress):
        ctrl, fig = validate(path, episodes)
        rows.append({"snapshot": path.name, "env_steps": ctrl.meta.get("env_steps"),
                     "seed_index": ctrl.meta.get("seed_index"), **fig})
    best = max(rows, key=lambda r: r["score"])
    finalists, final = rows, (lambda r: r)
    if rescore_top:
        top = sorted(rows, key=lambda r: r["score"], reverse=True)[:rescore_top]
        for r in tqdm(top, desc="re-score", unit="snapshot", disable=not progress):
            r["rescore"] = validate(Path(run_dir) / "snapshots" / r["snapshot"],
                                    rescore_episodes)[1]
        finalists, final = top, (lambda r: r["rescore"])
    if town_runs:
        for r in tqdm(finalists, desc="town", unit="snapshot", disable=not progress):
            fig = final(r)
            fig.update(validate_town(Path(run_dir) / "snapshots" / r["snapshot"], town_runs))
            fig["score"] -= collision_weight * (1.0 - fig["town_collision_free"])
    best = max(finalists, key=lambda r: final(r)["score"])
    best_path = Path(run_dir) / "snapshots" / best["snapshot"]
    copy_controller(best_path, Path(run_dir) / "selected.msgpack")
    if export is not None:
        copy_controller(best_path, Path(export))
    out = {"scenario": SCENARIO, "validation_seed": VALIDATION_SEED, "episodes": episodes,
           "collision_weight": collision_weight, "rescore_top": rescore_top,
           "rescore_episodes": rescore_episodes if rescore_top else None,
           "town_runs_per_traversal": town_runs or None,
           "town_validation_seed": TOWN_VALIDATION_SEED if town_runs else None,
           "best": best["snapshot"], "rows": rows}
    write_text(Path(run_dir) / "selection.json", json.dumps(out, indent=2) + "\n")
    return out


def table(result: dict) -> str:
    lines = [f"validation: {result['episodes']} episodes of {result['scenario']} from seed "
             f"{result['validation_seed']}; score = success - {result['collision_weight']} x "
             f"collision rate",
             f"  {'snapshot':28s}{'env steps':>10s}{'coll.-free':>11s}{'success':>9s}"
             f"{'time-out':>9s}{'score':>8s}"]
    for r in result["rows"]:
        mark = "  <- selected" if r["snapshot"] == result["best"] else ""
        lines.append(f"  {r['snapshot']:28s}{r['env_steps'] or 0:>10d}{_figs(r)}{mark}")
        if "rescore" in r:
            lines.append(f"  {'  re-scored':28s}{result['rescore_episodes']:>8d} ep"
                         f"{_figs(r['rescore'])}")
        town = r.get("rescore", r)
        if "town_runs" in town:
            lines.append(f"  {'  town':28s}{town['town_runs']:>8d} runs: "
                         f"{town['town_collision_runs']} with a collision "
                         f"({town['town_collisions']} collisions), collision-free "
                         f"{100 * town['town_collision_free']:.1f}% "
                         f"({town['town_collision_free_low']:.1f}-"
                         f"{town['town_collision_free_high']:.1f}), "
                         f"{town['town_timeouts']} time-outs, mean duration "
                         f"{town['town_mean_duration_s']:.1f} s")
    return "\n".join(lines)


def _figs(r: dict) -> str:
    return (f"{100 * r['collision_free']:>10.1f}%{100 * r['success']:>8.1f}%"
            f"{100 * r['timeout']:>8.1f}%{r['score']:>8.3f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m train.select", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="a training run folder (python -m train --out RUN)")
    ap.add_argument("--episodes", type=int, default=200, help="validation episodes")
    ap.add_argument("--collision-weight", type=float, default=3.0)
    ap.add_argument("--export", help="also copy the selected controller to this .msgpack path")
    ap.add_argument("--rescore-top", type=int, default=0,
                    help="re-evaluate the K best on --rescore-episodes episodes (0: no)")
    ap.add_argument("--rescore-episodes", type=int, default=1000)
    ap.add_argument("--min-env-steps", type=int, default=0,
                    help="skip snapshots of fewer env steps (default 0: none skipped)")
    ap.add_argument("--town-runs", type=int, default=0,
                    help="also drive the finalists through R validation runs of every town "
                         "traversal; their collisions lower the score (0: no)")
    args = ap.parse_args(argv)
    from crowdsim.atomic import exit_on_sigterm
    from crowdsim.paths import input_dir, output_file
    from crowdsim.rollout import use_all_cpu_cores

    exit_on_sigterm()
    if args.town_runs:
        use_all_cpu_cores()  # before JAX starts its backend: the town runs split over the cores
    try:
        input_dir("run", args.run)
        if args.export is not None:
            output_file("--export", args.export)
        result = select(args.run, args.episodes, args.collision_weight, args.export,
                        rescore_top=args.rescore_top, rescore_episodes=args.rescore_episodes,
                        min_env_steps=args.min_env_steps, town_runs=args.town_runs)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(table(result))
    if args.export:
        print(f"selected controller exported to {args.export}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
