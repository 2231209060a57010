"""Command line: ``python -m crowdsim simulate|render``, both with the rule driver.

simulate: Monte Carlo runs of one or more traversals, with a printed summary.
render:   the town map (PNG) and one Monte Carlo run replayed as an animation (GIF): run R of
          a traversal with --seed S is run R of `simulate --seed S` and `python -m eval --seed S`.
          `python -m eval render` replays a run driven by the learned controller.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from crowdsim.demand import DAYS, TIMES, DemandError, load_demand
from crowdsim.paths import UsageError, input_file
from crowdsim.replay import add_replay_arguments, check_replay_arguments, replay
from crowdsim.town import TownError, load_town


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m crowdsim", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="Monte Carlo runs of traversals, printed summary")
    sim.add_argument("--path", nargs="+", default=["A"], help="path name(s), e.g. A B C")
    sim.add_argument("--day", nargs="+", default=["Mon"], help=f"day(s) among {DAYS}")
    sim.add_argument("--time", nargs="+", default=["17:00"], help=f"time(s) among {TIMES}")
    sim.add_argument("--runs", type=int, default=100, help="Monte Carlo runs per traversal")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--town", type=Path, default=None, help="town JSON (default: shipped)")
    sim.add_argument("--demand", type=Path, default=None, help="demand JSON (default: shipped)")
    ren = sub.add_parser("render", help="town.png and one Monte Carlo run as traversal.gif, "
                                        "rule driver (python -m eval render: the controller)")
    add_replay_arguments(ren)
    return ap


def _fail(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def _simulate(args) -> None:
    import jax
    from tqdm import tqdm

    from crowdsim.rollout import simulate_traversals, traversal_grid

    if args.runs < 1:
        _fail(f"--runs: must be a positive integer (got {args.runs})")
    for opt, path in (("--town", args.town), ("--demand", args.demand)):
        if path is not None:
            input_file(opt, path)
    town = load_town(args.town)
    demand = load_demand(args.demand)
    grid = traversal_grid(town, paths=args.path, days=args.day, times=args.time)
    t0 = time.perf_counter()
    with tqdm(total=len(grid) * args.runs, unit="run", desc="simulating", leave=False) as bar:
        res = simulate_traversals(
            jax.random.key(args.seed), town, grid, args.runs, demand=demand,
            progress=lambda done, total: bar.update(done - bar.n),
        )
    wall = time.perf_counter() - t0
    print(f"{len(grid)} traversal(s) x {args.runs} runs in {wall:.1f} s (compilation included)")
    header = (f"{'traversal':<13} {'duration s':>12} {'near/s mean':>11} {'near max':>8} "
              f"{'peds':>6} {'collisions':>10} {'runs w/ coll':>12} {'stalled':>7}")
    print(header)
    for t in range(len(grid)):
        v = res.valid[t]
        near = res.near_counts[t][v]
        d = res.duration_s[t]
        print(f"{grid.label(t):<13} {d.mean():6.1f} ± {d.std():4.1f} {near.mean():11.2f} "
              f"{near.max():8d} {res.n_pedestrians[t].mean():6.1f} {res.collisions[t].sum():10d} "
              f"{np.mean(res.collisions[t] > 0):11.0%} {res.stalled[t].sum():7d}")


def _render(args) -> None:
    for line in replay(args, *check_replay_arguments(args)):
        print(line)


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["render"] and {"--driver", "--checkpoint"} & {a.split("=")[0] for a in argv}:
        _fail("render: python -m crowdsim render drives with the rule driver; replay a run "
              "driven by the learned controller with python -m eval render [--driver dqn] "
              "[--checkpoint FILE]")
    args = _parser().parse_args(argv)
    from crowdsim.atomic import enable_compilation_cache, exit_on_sigterm
    from crowdsim.rollout import use_all_cpu_cores

    exit_on_sigterm()
    use_all_cpu_cores()  # before JAX starts its backend: one host device per core
    enable_compilation_cache()
    try:
        {"simulate": _simulate, "render": _render}[args.command](args)
    except (TownError, DemandError, UsageError) as e:  # each names the option
        _fail(str(e))


if __name__ == "__main__":
    main()
