"""The replay command: one Monte Carlo run of a traversal drawn as a GIF, beside the town map,
and the frame of its first contact as a PNG when it has one.

Shared by ``python -m crowdsim render`` (the rule driver) and ``python -m eval render`` (the
learned controller by default, or the rule driver): run R of a traversal with ``--seed S`` is
run R of ``python -m crowdsim simulate --seed S`` and of ``python -m eval --seed S``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from crowdsim.demand import DAYS, TIMES, day_index, load_demand, time_index
from crowdsim.paths import UsageError, input_file, output_dir
from crowdsim.town import TownError, load_town


def add_replay_arguments(ap: argparse.ArgumentParser) -> None:
    """The options that say which run to replay, and where to write it."""
    ap.add_argument("--out", type=Path, default=Path("results"),
                    help="folder for town.png and traversal.gif (default results)")
    ap.add_argument("--path", default="A")
    ap.add_argument("--day", default="Sat", help=f"one of {DAYS}")
    ap.add_argument("--time", default="19:00", help=f"one of {TIMES}")
    ap.add_argument("--run", type=int, default=0,
                    help="which Monte Carlo run of the traversal: run R of `python -m eval "
                         "--seed S` (and of `python -m crowdsim simulate --seed S`) is "
                         "--seed S --run R")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=None,
                    help="length of the animation (default: until the car arrives)")
    ap.add_argument("--every", type=int, default=3,
                    help="draw every N-th frame (default 3: a 5 frames/s GIF of the 15 FPS run)")
    ap.add_argument("--town", type=Path, default=None, help="town JSON (default: shipped)")
    ap.add_argument("--demand", type=Path, default=None, help="demand JSON (default: shipped)")


def check_replay_arguments(args) -> tuple:
    """(town, demand) of the replay after checking every option; raises UsageError, TownError
    or DemandError naming the first bad one, before any simulation."""
    for opt, path in (("--town", args.town), ("--demand", args.demand)):
        if path is not None:
            input_file(opt, path)
    output_dir("--out", args.out)
    town = load_town(args.town)
    demand = load_demand(args.demand)
    if args.path not in town.path_names:
        raise TownError(f"--path: unknown path {args.path!r}; this town has "
                        f"{list(town.path_names)}")
    day_index(args.day, "--day")
    time_index(args.time, "--time")
    if args.seconds is not None and not args.seconds > 0:
        raise UsageError(f"--seconds: must be positive (got {args.seconds})")
    if args.every < 1:
        raise UsageError(f"--every: must be a positive integer (got {args.every})")
    for name in ("run", "seed"):
        if getattr(args, name) < 0:
            raise UsageError(f"--{name}: must be a non-negative integer "
                             f"(got {getattr(args, name)})")
    return town, demand


def replay(args, town, demand, driver=None, driver_name: str = "rule") -> list[str]:
    """Write town.png, traversal.gif and (if the car touched a walker) contact.png of the run
    that `args` names, driven by `driver` (default: the rule driver); returns the lines to
    print."""
    import jax

    from crowdsim.render import record_run, save_frame_png, save_town_png, save_traversal_gif
    from crowdsim.rollout import run_key, traversal_grid

    png = save_town_png(town, args.out / "town.png")
    t = traversal_grid(town).index(args.path, args.day, args.time)
    key = run_key(jax.random.key(args.seed), t, args.run)
    rec = record_run(key, town, args.path, args.day, args.time, seconds=args.seconds,
                     every=args.every, demand=demand, driver=driver)
    title = f"path {args.path}, {args.day} {args.time}, run {args.run} ({driver_name} driver)"
    lines = [f"wrote {png}",
             f"{title}: {rec['collisions']} collision(s), "
             f"{'arrived after' if rec['arrived'] else 'not arrived in'} "
             f"{rec['duration_s']:.1f} s"]
    if len(rec["contact_frame"]):
        first = min(int(rec["contact_frame"][0]), len(rec["car_xy"]) - 1)
        shot = save_frame_png(town, rec, first, args.out / "contact.png",
                              title=f"{title}: its first contact")
        lines.append(f"wrote {shot} (the frame of the first contact, "
                     f"t = {rec['contact_t_s'][0]:.1f} s)")
    lines.append(f"wrote {save_traversal_gif(town, rec, args.out / 'traversal.gif', title=title)}")
    return lines
