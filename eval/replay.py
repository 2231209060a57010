"""``python -m eval render``: one run of the experiment replayed as a GIF, driven as it was.

Run R of traversal (path, day, time) with ``--seed S`` is run R of ``python -m eval --seed S``
(``driving.json`` lists the runs with a collision by traversal and run index), driven by the
learned controller (``--driver dqn``, the default, as in the experiment; ``--checkpoint`` for
another one) or by the rule driver (``--driver rule``). Writes town.png and traversal.gif to
``--out``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from crowdsim.demand import DemandError
from crowdsim.paths import UsageError
from crowdsim.replay import add_replay_arguments, check_replay_arguments, replay
from crowdsim.town import TownError
from eval.drivers import DRIVERS


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m eval render", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_replay_arguments(ap)
    ap.add_argument("--driver", default="dqn", choices=DRIVERS,
                    help="who drives: the learned controller (default) or the rule driver")
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="controller.msgpack (or its folder) for --driver dqn "
                         "(default: the shipped controller)")
    return ap


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from crowdsim.atomic import enable_compilation_cache, exit_on_sigterm
    from crowdsim.rollout import use_all_cpu_cores
    from eval.drivers import make_driver, resolve_checkpoint

    exit_on_sigterm()
    use_all_cpu_cores()  # before JAX starts its backend: one host device per core
    try:
        if args.driver == "rule" and args.checkpoint is not None:
            raise UsageError("--checkpoint: only for --driver dqn")
        resolve_checkpoint(args.checkpoint)
        town, demand = check_replay_arguments(args)
    except (TownError, DemandError, ValueError) as e:  # each names its option
        print(f"error: {e}", file=sys.stderr)
        return 2
    enable_compilation_cache()
    driver = make_driver(args.driver, args.checkpoint)
    for line in replay(args, town, demand, driver=driver, driver_name=args.driver):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
