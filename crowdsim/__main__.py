"""Command line: ``python -m crowdsim simulate|render``.

simulate: Monte Carlo runs of one or more traversals, with a printed summary.
render:   the town map (PNG) and one Monte Carlo run replayed as an animation (GIF): run R of
          a traversal with --seed S is run R of `simulate --seed S` and `python -m eval --seed S`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from crowdsim.demand import DAYS, TIMES, DemandError, day_index, load_demand, time_index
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
    ren = sub.add_parser("render", help="town.png and one Monte Carlo run as traversal.gif")
    ren.add_argument("--out", type=Path, default=Path("results"))
    ren.add_argument("--path", default="A")
    ren.add_argument("--day", default="Sat")
    ren.add_argument("--time", default="19:00")
    ren.add_argument("--run", type=int, default=0,
                     help="which Monte Carlo run of the traversal: run R of `python -m eval "
                          "--seed S` (and of `simulate --seed S`) is --seed S --run R")
    ren.add_argument("--seed", type=int, default=0)
    ren.add_argument("--driver", default="dqn", choices=("dqn", "rule"),
                     help="who drives: the learned controller (default) or the rule driver")
    ren.add_argument("--checkpoint", type=Path, default=None,
                     help="controller.msgpack (or its folder) for --driver dqn "
                          "(default: the shipped controller)")
    ren.add_argument("--seconds", type=float, default=None,
                     help="length of the animation (default: until the car arrives)")
    ren.add_argument("--town", type=Path, default=None)
    ren.add_argument("--demand", type=Path, default=None)
    return ap


def _fail(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def _simulate(args) -> None:
    import jax
    from tqdm import tqdm

    from crowdsim.rollout import simulate_traversals, traversal_grid

    if args.runs < 1:
        _fail(f"--runs must be a positive integer (got {args.runs})")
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


def _render_driver(args):
    """The driver of `python -m crowdsim render`: the rule driver, or the learned controller
    (imported here, at the command line, so that the library crowdsim imports nothing of the
    project's other packages)."""
    if args.driver == "rule":
        return None
    from eval.drivers import make_dqn_driver

    try:
        return make_dqn_driver(args.checkpoint)
    except ValueError as e:  # names --checkpoint
        _fail(str(e))


def _render(args) -> None:
    import jax

    from crowdsim.render import record_run, save_town_png, save_traversal_gif
    from crowdsim.rollout import run_key, traversal_grid

    town = load_town(args.town)
    demand = load_demand(args.demand)
    if args.path not in town.path_names:
        _fail(f"--path: unknown path {args.path!r}; this town has {list(town.path_names)}")
    day_index(args.day, "--day")
    time_index(args.time, "--time")
    if args.seconds is not None and not args.seconds > 0:
        _fail(f"--seconds must be positive (got {args.seconds})")
    for name in ("run", "seed"):
        if getattr(args, name) < 0:
            _fail(f"--{name} must be a non-negative integer (got {getattr(args, name)})")
    driver = _render_driver(args)
    png = save_town_png(town, args.out / "town.png")
    print(f"wrote {png}")
    t = traversal_grid(town).index(args.path, args.day, args.time)
    key = run_key(jax.random.key(args.seed), t, args.run)
    rec = record_run(key, town, args.path, args.day, args.time, seconds=args.seconds,
                     demand=demand, driver=driver)
    title = f"path {args.path}, {args.day} {args.time}, run {args.run} ({args.driver} driver)"
    gif = save_traversal_gif(town, rec, args.out / "traversal.gif", title=title)
    print(f"{title}: {rec['collisions']} collision(s), "
          f"{'arrived after' if rec['arrived'] else 'not arrived in'} {rec['duration_s']:.1f} s")
    print(f"wrote {gif}")


def main(argv=None) -> None:
    args = _parser().parse_args(argv)
    from crowdsim.atomic import enable_compilation_cache
    from crowdsim.rollout import use_all_cpu_cores

    use_all_cpu_cores()  # before JAX starts its backend: one host device per core
    enable_compilation_cache()
    try:
        {"simulate": _simulate, "render": _render}[args.command](args)
    except (TownError, DemandError) as e:
        _fail(str(e))


if __name__ == "__main__":
    main()
