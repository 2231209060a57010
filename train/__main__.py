"""Command line: ``python -m train [--config FILE.json] [--out DIR] [--resume] [--FIELD VALUE]...``

With no options it trains the shipped recipe (``train/configs/shipped.json``, the defaults of
:class:`train.config.TrainConfig`); ``--config train/configs/paper.json`` trains the paper's
network and hyper-parameters. Every field is also an option (``--num-envs 16`` or
``--num_envs 16``) that overrides the file. The resolved config is written to
``DIR/config.json``; ``--out DIR --resume`` continues DIR from its latest checkpoint with that
saved config (options may repeat it, not change it). Progress is shown per chunk and a summary
at the end.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from dataclasses import fields

from crowdsim.paths import UsageError, input_dir, input_file, output_dir, output_file
from train.config import TrainConfig, load_config

DEFAULT_OUT = "results/train"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", help="JSON file with any subset of the config fields "
                    "(default: the shipped recipe, train/configs/shipped.json)")
    ap.add_argument("--out", default=None, help=f"run folder (default {DEFAULT_OUT})")
    ap.add_argument("--resume", action="store_true",
                    help="continue --out (required) from its latest checkpoint, with its saved "
                         "config")
    ap.add_argument("--export", help="also copy the final controller to this .msgpack path")
    group = ap.add_argument_group("config fields (defaults: the shipped recipe)")
    for f in fields(TrainConfig):
        group.add_argument(f"--{f.name.replace('_', '-')}", f"--{f.name}", dest=f.name,
                           default=None, metavar=f.type.upper(),
                           help=f"default {f.default!r}")
    return ap


def _resolve(args, overrides: dict) -> TrainConfig:
    """The run's config after checking every path option; UsageError or ValueError naming the
    option, before anything is written."""
    from pathlib import Path

    if args.resume:
        if args.out is None:
            raise UsageError("--resume: needs --out RUN, the run folder to continue")
        out = input_dir("--out", args.out)
        if _latest_checkpoint(out) is None:
            raise UsageError(f"--resume: no checkpoint in {str(out / 'checkpoints')!r}; nothing "
                             "to resume (leave out --resume to start a new run there)")
        if args.config is not None:
            raise UsageError(f"--config: a resumed run uses its saved config "
                             f"({str(out / 'config.json')!r}); leave --config out")
        source = input_file("--out", Path(out) / "config.json")
    else:
        output_dir("--out", DEFAULT_OUT if args.out is None else args.out)
        source = None if args.config is None else input_file("--config", args.config)
    if args.export is not None:
        output_file("--export", args.export)
    config = load_config(source, overrides, option="--out" if args.resume else "--config")
    if config.init_controller:
        input_file("--init-controller", config.init_controller)
    return config


def _latest_checkpoint(out) -> int | None:
    """The newest complete checkpoint's step in run folder `out`, or None; creates nothing."""
    folder = out / "checkpoints"
    if not folder.is_dir():
        return None
    from train.checkpoint import Checkpointer

    with Checkpointer(folder, read_only=True) as ckpt:
        return ckpt.latest_step()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    overrides = {f.name: getattr(args, f.name) for f in fields(TrainConfig)
                 if getattr(args, f.name) is not None}
    from pathlib import Path

    from crowdsim.atomic import exit_on_sigterm

    exit_on_sigterm()
    try:
        config = _resolve(args, overrides)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    args.out = DEFAULT_OUT if args.out is None else args.out

    from tqdm import tqdm

    from train.run import run

    command = "python -m train " + " ".join(shlex.quote(a) for a in argv)
    # a resumed run starts at the chunk after its latest checkpoint (checkpoint steps are
    # iterations)
    done = 0
    if args.resume:
        done = _latest_checkpoint(Path(args.out)) // config.iterations_per_chunk
    bar = tqdm(total=config.num_chunks, initial=done, unit="chunk", desc="train")
    t0 = time.time()

    def progress(r):
        bar.update(1)
        shown = dict(steps=r["env_steps"], ret=f"{r['mean_return']:.2f}",
                     succ=f"{r['success_rate']:.2f}", coll=f"{r['collision_rate']:.2f}",
                     eps=f"{r['epsilon']:.2f}")
        if config.collision_rate_target > 0:  # the constrained objective's multiplier
            shown["mult"] = f"{r['collision_multiplier']:.2f}"
        bar.set_postfix(**shown)

    try:
        state, records = run(config, args.out, resume=args.resume, progress=progress,
                             command=command)
    except ValueError as e:  # a resumed run whose options change its saved config
        bar.close()
        print(f"error: {e}", file=sys.stderr)
        return 2
    bar.close()
    elapsed = time.time() - t0
    last = [r for r in records if r["chunk"] == records[-1]["chunk"]] if records else []
    print(f"trained {config.num_seeds} seed(s), {config.total_steps} env steps each, "
          f"in {elapsed:.0f} s; run folder {args.out}")
    for r in last:
        print(f"  seed {r['seed_index']}: last chunk {r['episodes']} episodes, "
              f"mean return {r['mean_return']:.3f}, success {r['success_rate']:.3f}, "
              f"collisions {r['collision_rate']:.3f}, updates {r['updates']}")
    if args.export:
        from train.controller import copy_controller

        copy_controller(Path(args.out) / "controller.msgpack", args.export)
        print(f"controller exported to {args.export}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
