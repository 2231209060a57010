"""The look-ahead guide driving alone: how good a teacher is before a learner imitates it.

A learner trained with ``--guide-kind lookahead`` can at best match its teacher, so choosing a
teacher comes first. This plays :func:`train.lookahead.lookahead_action` (privileged: it reads
the true state) as the policy, one decision every ``action_repeat`` frames, on the validation
episodes of :mod:`train.select` (``VALIDATION_SEED``; never the Table V test episodes unless
``--seed`` says so), and prints collision-free, success and time-out percentages.

Every ``guide_*`` field of :class:`train.config.TrainConfig` (and ``action_repeat``) is an
option, as for ``python -m train``, so a teacher measured here is the one a run with the same
options imitates::

    python -m train.teacher --guide-margin-m 0.1 --guide-margin-s 0.3 \\
        --guide-margin-above-mps 0 --guide-creep-mps 4 [--episodes 200] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import fields

import jax

from train.config import TrainConfig, load_config
from train.select import SCENARIO, VALIDATION_SEED

TEACHER_FIELDS = ("action_repeat",) + tuple(
    f.name for f in fields(TrainConfig) if f.name.startswith("guide_") and f.name not in
    ("guide_prob", "guide_kind", "guide_gap_m", "guide_predict_s"))
# This command's defaults where they differ from the config's: the shipped controller's
# action_repeat and its teacher's margin_m, margin_above_mps and creep. That teacher also keeps
# guide_margin_s 0.4 within guide_corridor_m 0.3 (train/data/controller.json), which these
# defaults leave at the config's (0.3, everybody).
SHIPPED_TEACHER = {"action_repeat": "3", "guide_margin_m": "0.1",
                   "guide_margin_above_mps": "0", "guide_creep_mps": "4"}


def evaluate_teacher(config: TrainConfig, scenario: str = SCENARIO, episodes: int = 200,
                     seed: int = VALIDATION_SEED):
    """:class:`crowdsim.evaluate.EvalResult` of the look-ahead guide of `config` driving alone
    (the env's own outcomes), each decision held for ``config.action_repeat`` frames."""
    import crowdsim
    from train.dqn import lookahead_params
    from train.evaluate import evaluate_held
    from train.lookahead import lookahead_action

    env, params = crowdsim.make(scenario)
    lp = lookahead_params(config)

    def policy(key, obs, state, p):
        del key, obs
        return lookahead_action(env, state, p, lp)

    return evaluate_held(env, params, policy, jax.random.key(seed), episodes,
                         config.action_repeat, chunk_size=100)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m train.teacher", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=VALIDATION_SEED,
                    help="episode seed (default: the validation seed of train.select)")
    ap.add_argument("--scenario", default=SCENARIO,
                    choices=["intersection-3way", "intersection-4way"])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    defaults = TrainConfig()
    for name in TEACHER_FIELDS:
        default = SHIPPED_TEACHER.get(name, getattr(defaults, name))
        ap.add_argument(f"--{name.replace('_', '-')}", dest=name, default=None,
                        help=f"default {default} (the shipped controller's teacher)")
    args = ap.parse_args(argv)
    overrides = {**SHIPPED_TEACHER, "guide_kind": "lookahead"}
    overrides.update({n: getattr(args, n) for n in TEACHER_FIELDS if getattr(args, n) is not None})
    try:
        if not isinstance(args.episodes, int) or args.episodes < 1:
            raise ValueError(f"episodes: must be a positive integer (got {args.episodes!r})")
        config = load_config(None, overrides)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    s = evaluate_teacher(config, args.scenario, args.episodes, args.seed).summary()
    teacher = {n: getattr(config, n) for n in TEACHER_FIELDS}
    if args.json:
        print(json.dumps({"scenario": args.scenario, "seed": args.seed, "teacher": teacher,
                          **s}))
    else:
        print(f"teacher {teacher}\n{args.scenario}, {args.episodes} episodes from seed "
              f"{args.seed}: collision-free {s['collision_free_pct']:.1f}%, success "
              f"{s['success_pct']:.1f}%, time-out {s['timeout_pct']:.1f}%, crossing time "
              f"{s['mean_crossing_time_s']:.2f} s, mean speed {s['mean_speed_mps']:.2f} m/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
