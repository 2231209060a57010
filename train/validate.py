"""Confirm controllers on a validation seed of their own: town runs and 3-way episodes.

``train.select`` picks a snapshot on its own validation samples, so its winner looks safer on
them than it is (the best of many draws). This drives each given controller, deciding at its
``decision_frames`` as in the experiment, through ``--town-runs`` runs of every town traversal
and ``--episodes`` episodes of the 3-way intersection, all from ``--seed`` (default
20261223, the confirmation seed of ``docs/experiments.md``), and prints, per controller, the
runs with a collision and the collisions, the collision-free share with its Wilson 95%
interval, the time-outs and the mean travel time, and the 3-way collision-free and success
shares with their intervals. Controllers of one network share one compilation.

The seed may be neither the experiment's default (0: its runs) nor the test seed of
``train.evaluate`` (its episodes are looked at once, for the shipped controller). The unseen
4-way intersection is not used.

Command line::

    python -m train.validate CONTROLLER [CONTROLLER ...] [--seed 20261223]
                             [--town-runs 10] [--episodes 1000] [--out FILE.json]

Each CONTROLLER is a ``controller.msgpack``-style file (its ``.json`` beside it) or a folder
holding ``controller.msgpack``; ``--out`` writes every controller's figures as JSON.

With ``--incumbent CONTROLLER`` (the controller in use, validated on the same seed) it also
chooses, by a rule fixed before the figures are seen (:func:`choose`): among the candidates
that collide in fewer town runs and 3-way episodes than the incumbent, the best score, where
score = 3-way success - 3 x (1 - 3-way collision-free) - 3 x the share of town runs with a
collision (``train.select``'s score with its town runs); no candidate when none collides
less. A higher score bought with more collisions is never a choice.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

CONFIRMATION_SEED = 20_261_223
EXPERIMENT_SEED = 0  # python -m eval's default seed: its runs are not for choosing
COLLISION_WEIGHT = 3.0  # of the score: train.select's default


def check_seed(seed) -> int:
    """`seed` as a validation seed, or ValueError naming ``--seed`` and the value."""
    from train.evaluate import EVAL_SEED

    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"--seed: must be a non-negative integer (got {seed!r})")
    if seed == EXPERIMENT_SEED:
        raise ValueError(f"--seed: {seed} is the experiment's seed (its runs are not for "
                         f"choosing a controller)")
    if seed == EVAL_SEED:
        raise ValueError(f"--seed: {seed} is the test seed of train.evaluate (looked at once, "
                         f"for the shipped controller)")
    return seed


def check_inputs(paths, seed, town_runs, episodes) -> list[Path]:
    """The controllers' weight files, once the seed and sizes are valid; ValueError naming
    the first bad field and its value otherwise."""
    from train.driver import resolve_checkpoint

    check_seed(seed)
    for name, v in (("town_runs", town_runs), ("episodes", episodes)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"--{name.replace('_', '-')}: must be a positive integer "
                             f"(got {v!r})")
    if not paths:
        raise ValueError("controller: give at least one controller to validate")
    return [resolve_checkpoint(p, "controller") for p in paths]


def validate(paths, seed: int = CONFIRMATION_SEED, town_runs: int = 10,
             episodes: int = 1000, progress: bool = True) -> list[dict]:
    """One dict per controller path: ``{"controller", "seed", town figures of
    :func:`train.select.validate_town`, "three_way": figures of
    :func:`train.evaluate.figures`}``. Inputs are checked before any work."""
    resolved = check_inputs(paths, seed, town_runs, episodes)
    import jax
    from tqdm import tqdm

    import crowdsim
    from train.controller import load_controller
    from train.evaluate import evaluate_controller, figures
    from train.select import SCENARIO, validate_town

    env, params = crowdsim.make(SCENARIO)
    rows = []
    for path in tqdm(resolved, desc="validate", unit="controller", disable=not progress):
        town = validate_town(path, town_runs, seed=seed)
        result = evaluate_controller(load_controller(path), env, params, jax.random.key(seed),
                                     episodes)
        rows.append({"controller": str(path), "seed": seed, **town,
                     "three_way": figures(result)})
    return rows


def collided(row: dict) -> int:
    """Town runs and 3-way episodes of a :func:`validate` row that had a collision."""
    three = row["three_way"]
    return row["town_collision_runs"] + round(three["episodes"] * (1.0 - three["collision_free"]))


def score(row: dict, collision_weight: float = COLLISION_WEIGHT) -> float:
    """3-way success - w (1 - 3-way collision-free) - w x the share of town runs with a
    collision, of a :func:`validate` row (fractions): higher is better."""
    from train.select import score as episode_score

    return (episode_score(row["three_way"], collision_weight)
            - collision_weight * (1.0 - row["town_collision_free"]))


def choose(rows: list[dict], incumbent: dict | None = None,
           collision_weight: float = COLLISION_WEIGHT) -> dict | None:
    """The candidate row to ship: the best :func:`score` among the `rows` that collide in
    fewer town runs and 3-way episodes (:func:`collided`) than the `incumbent` row (among all
    of them without one); None when none collides less. Ties go to the earlier row."""
    eligible = [r for r in rows if incumbent is None or collided(r) < collided(incumbent)]
    if not eligible:
        return None
    return max(eligible, key=lambda r: score(r, collision_weight))


def choice_line(choice: dict | None, incumbent: dict) -> str:
    """The printed verdict of :func:`choose` against `incumbent`."""
    if choice is None:
        return (f"choice: none; no candidate collides in fewer than the incumbent's "
                f"{collided(incumbent)} town runs and 3-way episodes (score "
                f"{score(incumbent):.3f}): keep {incumbent['controller']}")
    return (f"choice: {choice['controller']} (score {score(choice):.3f}, {collided(choice)} "
            f"town runs and 3-way episodes with a collision, against the incumbent's "
            f"{collided(incumbent)} and score {score(incumbent):.3f})")


def line(row: dict) -> str:
    """One printed line of a :func:`validate` row."""
    w = row["three_way"]
    return (f"{row['controller']}: town {row['town_collision_runs']} of {row['town_runs']} "
            f"runs with a collision ({row['town_collisions']} collisions), collision-free "
            f"{100 * row['town_collision_free']:.1f}% ({row['town_collision_free_low']:.1f}-"
            f"{row['town_collision_free_high']:.1f}), {row['town_timeouts']} time-outs, "
            f"{row['town_mean_duration_s']:.1f} s; 3-way collision-free "
            f"{100 * w['collision_free']:.1f}% ({100 * w['collision_free_low']:.1f}-"
            f"{100 * w['collision_free_high']:.1f}), success {100 * w['success']:.1f}% "
            f"({100 * w['success_low']:.1f}-{100 * w['success_high']:.1f}), time-outs "
            f"{100 * w['timeout']:.1f}%")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m train.validate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("controllers", nargs="+", metavar="CONTROLLER")
    ap.add_argument("--seed", type=int, default=CONFIRMATION_SEED)
    ap.add_argument("--town-runs", type=int, default=10,
                    help="runs of each of the 147 town traversals (default 10: 1,470 runs)")
    ap.add_argument("--episodes", type=int, default=1000, help="3-way episodes")
    ap.add_argument("--out", help="also write the figures to this JSON file")
    ap.add_argument("--incumbent", metavar="CONTROLLER",
                    help="the controller in use: validate it too and choose among the others "
                         "by the rule above")
    args = ap.parse_args(argv)
    from crowdsim.atomic import exit_on_sigterm, write_text
    from crowdsim.paths import output_file
    from crowdsim.rollout import use_all_cpu_cores

    exit_on_sigterm()
    try:
        out = None if args.out is None else output_file("--out", args.out)
        paths = args.controllers + ([] if args.incumbent is None else [args.incumbent])
        check_inputs(paths, args.seed, args.town_runs, args.episodes)
        if args.incumbent is not None and args.incumbent in args.controllers:
            raise ValueError(f"--incumbent: {args.incumbent!r} is also a candidate")
        use_all_cpu_cores()  # before JAX starts its backend: the town runs split over the cores
        rows = validate(paths, args.seed, args.town_runs, args.episodes)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for row in rows:
        print(line(row))
    result: object = rows
    if args.incumbent is not None:
        candidates, incumbent = rows[:-1], rows[-1]
        choice = choose(candidates, incumbent)
        print(choice_line(choice, incumbent))
        result = {"candidates": candidates, "incumbent": incumbent,
                  "choice": None if choice is None else choice["controller"]}
    if out is not None:
        write_text(Path(out), json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
