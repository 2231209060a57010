"""N-episode evaluation of any policy on the env, as in the controller paper's Table V.

A policy is a function ``policy(key, obs, state, params) -> i32[]`` of one env (it is vmapped
over the episodes). A learned controller looks at ``obs`` only; the rule-based baseline reads the
true car, route and pedestrians from ``state`` and ``params`` (privileged, like the paper's).
A policy may also be a callable pytree (a ``flax.struct`` dataclass, say): its array leaves are
then arguments of the compiled program, not constants in it, so policies that differ only in
those arrays (networks of one architecture with other weights) share one compilation.

:func:`evaluate` runs the N episodes side by side: every env starts from its own key and steps
(with auto-reset) for ``max_steps_in_episode`` steps, by when every first episode has ended;
only each env's first episode is recorded.

Command line (prints the Table V figures)::

    python -m crowdsim.evaluate --scenario intersection-3way intersection-4way --episodes 250
"""

from __future__ import annotations

import argparse
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from crowdsim.driver import DriverInput, RuleDriverParams, make_rule_based_driver
from crowdsim.scenarios import SCENARIOS, EnvParams
from crowdsim.vehicle import VehicleParams

Policy = Callable[..., jax.Array]
RATES = ("collision_free", "success", "timeout", "speeding")  # percentages with intervals


def wilson_interval_pct(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """(low, high) percent: the Wilson score interval of k successes in n trials
    (scipy.stats.binomtest's ``proportion_ci(method="wilson")``)."""
    from scipy.stats import binomtest

    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=level, method="wilson")
    return 100.0 * float(ci.low), 100.0 * float(ci.high)
OUTCOMES = ("collision", "goal", "success", "timeout", "speeding", "crossing_time_s",
            "mean_speed", "min_distance_m", "mean_closest_distance_m", "episode_return",
            "episode_length")


def rule_based_policy(
    params: RuleDriverParams | None = None, vehicle: VehicleParams | None = None
) -> Policy:
    """The time-to-collision driver of :mod:`crowdsim.driver` as a policy on the env."""
    driver = make_rule_based_driver(params, vehicle)

    def policy(key, obs, state, env_params: EnvParams):
        del key, obs
        return driver(DriverInput(car=state.car, route=env_params.route, peds=state.peds))

    return policy


def random_policy(n_actions: int = 4) -> Policy:
    """Uniformly random actions."""

    def policy(key, obs, state, env_params):
        del obs, state, env_params
        return jax.random.randint(key, (), 0, n_actions, jnp.int32)

    return policy


@struct.dataclass
class ConstantPolicy:
    """The same action at every step; the action is a pytree leaf, so every constant policy
    shares one compiled evaluation."""

    action: jax.Array  # i32[]

    def __call__(self, key, obs, state, env_params) -> jax.Array:
        del key, obs, state, env_params
        return self.action


def constant_policy(action: int) -> Policy:
    """The same action at every step (0: full brake ... 3: full throttle)."""
    return ConstantPolicy(action=jnp.asarray(action, jnp.int32))


@dataclass(frozen=True)
class EvalResult:
    """Per-episode outcomes (NumPy, N episodes) and their Table V summary."""

    collision: np.ndarray  # bool[N]
    goal: np.ndarray  # bool[N]: reached the end of the path
    success: np.ndarray  # bool[N]: goal, no collision, speed limit never exceeded
    timeout: np.ndarray  # bool[N]
    speeding: np.ndarray  # bool[N]
    crossing_time_s: np.ndarray  # f32[N]: episode duration
    mean_speed: np.ndarray  # f32[N]: m/s, over the episode's steps
    min_distance_m: np.ndarray  # f32[N]: closest approach to the car body (inf: nobody)
    mean_closest_distance_m: np.ndarray  # f32[N]: closest distance averaged over steps
    episode_return: np.ndarray  # f32[N]
    episode_length: np.ndarray  # i32[N]: steps

    @property
    def n_episodes(self) -> int:
        return len(self.collision)

    def summary(self) -> dict[str, float]:
        """Table V: percentages, each with its Wilson 95% interval (``<rate>_pct_low`` and
        ``_high``), and means (crossing time over episodes that reached the goal; distances
        over episodes that met a pedestrian). nan where no episode qualifies."""

        def mean(x, keep=None):
            x = np.asarray(x, np.float64)
            keep = np.isfinite(x) if keep is None else keep & np.isfinite(x)
            return float(x[keep].mean()) if keep.any() else math.nan

        n = self.n_episodes
        counts = {"collision_free": int(np.sum(~self.collision)),
                  "success": int(np.sum(self.success)), "timeout": int(np.sum(self.timeout)),
                  "speeding": int(np.sum(self.speeding))}
        rates = {}
        for name in RATES:
            lo, hi = wilson_interval_pct(counts[name], n)
            rates |= {f"{name}_pct": 100.0 * counts[name] / n, f"{name}_pct_low": lo,
                      f"{name}_pct_high": hi}
        return {
            "episodes": float(n),
            **rates,
            "mean_crossing_time_s": mean(self.crossing_time_s, self.goal),
            "mean_speed_mps": mean(self.mean_speed),
            "mean_min_distance_m": mean(self.min_distance_m),
            "mean_closest_distance_m": mean(self.mean_closest_distance_m),
            "mean_return": mean(self.episode_return),
        }


def _run(env, params: EnvParams, policy: Policy, keys, n_steps: int):
    """Outcome arrays of each env's first episode; keys: key[N]."""

    def one(key):
        k_reset, k_loop = jax.random.split(key)
        obs, state = env.reset(k_reset, params)
        init = {name: jnp.zeros((), dt) for name, dt in _dtypes(env, params).items()}

        def body(carry, key_t):
            obs, state, record, recorded = carry
            k_act, k_step = jax.random.split(key_t)
            action = policy(k_act, obs, state, params)
            obs, state, _, _, _, info = env.step(k_step, state, action, params)
            first = info["done"] & ~recorded
            record = {k: jnp.where(first, info[k], v) for k, v in record.items()}
            return (obs, state, record, recorded | info["done"]), None

        carry = (obs, state, init, jnp.asarray(False))
        (_, _, record, _), _ = jax.lax.scan(body, carry, jax.random.split(k_loop, n_steps))
        return record

    return jax.vmap(one)(keys)


@functools.lru_cache(maxsize=16)
def _episodes_of_pytree_policies(env, n_steps: int):
    """The jitted episodes of `env` for pytree policies, one per (env, n_steps): every policy
    of one structure and shapes then runs the same compiled program."""
    return jax.jit(lambda keys, p, pol: _run(env, p, pol, keys, n_steps))


def _is_plain_function(policy) -> bool:
    """True when `policy` is a leaf for JAX (a function), False for a callable pytree."""
    leaves = jax.tree.leaves(policy)
    return len(leaves) == 1 and leaves[0] is policy


def _dtypes(env, params):
    _, state = jax.eval_shape(env.reset, jax.random.key(0), params)
    info = jax.eval_shape(lambda s: env.step_env(jax.random.key(0), s, 0, params)[-1], state)
    return {k: info[k].dtype for k in OUTCOMES}


def evaluate(env, params: EnvParams, policy: Policy, key, n_episodes: int = 250,
             chunk_size: int = 1024, n_steps: int | None = None) -> EvalResult:
    """Run `n_episodes` episodes of `policy` side by side (in chunks) and collect outcomes.

    Episode i starts from ``fold_in(key, i)``, so results do not depend on the chunk size.
    `n_steps`: calls of ``env.step`` per episode (default ``params.max_steps_in_episode``; an
    env wrapper that plays several frames per step needs fewer).
    """
    if not isinstance(n_episodes, (int, np.integer)) or n_episodes < 1:
        raise ValueError(f"n_episodes: must be a positive integer (got {n_episodes!r})")
    if not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"chunk_size: must be a positive integer (got {chunk_size!r})")
    n_steps = int(params.max_steps_in_episode) if n_steps is None else int(n_steps)
    if _is_plain_function(policy):
        run = jax.jit(lambda keys, p: _run(env, p, policy, keys, n_steps))
    else:
        run_with = _episodes_of_pytree_policies(env, n_steps)

        def run(keys, p):
            return run_with(keys, p, policy)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n_episodes, dtype=jnp.uint32))
    size = min(chunk_size, n_episodes)
    parts = []
    for lo in range(0, n_episodes, size):
        chunk = keys[lo: lo + size]
        n = chunk.shape[0]
        if n < size:  # pad the last chunk to the compiled size; the padding is sliced off
            chunk = jnp.concatenate([chunk, jnp.repeat(chunk[:1], size - n, axis=0)])
        out = run(chunk, params)
        parts.append({k: np.asarray(v)[:n] for k, v in out.items()})
    res = {k: np.concatenate([p[k] for p in parts]) for k in OUTCOMES}
    return EvalResult(**res)


def format_summary(name: str, summary: dict[str, float]) -> str:
    """One line per figure, for the command line."""
    rows = [f"{name}: {int(summary['episodes'])} episodes"]
    for k, v in summary.items():
        if k == "episodes" or k.endswith(("_pct_low", "_pct_high")):
            continue
        line = f"  {k:26s} {v:8.2f}"
        if f"{k}_low" in summary:
            line += f"   (95% Wilson {summary[k + '_low']:.2f}-{summary[k + '_high']:.2f})"
        rows.append(line)
    return "\n".join(rows)


def main(argv=None) -> None:
    """Command line: Table V figures of a policy on scenarios (prints a summary per scenario)."""
    from crowdsim.env import make

    ap = argparse.ArgumentParser(prog="python -m crowdsim.evaluate", description=__doc__)
    ap.add_argument("--scenario", nargs="+", default=["intersection-3way", "intersection-4way"],
                    choices=list(SCENARIOS))
    ap.add_argument("--episodes", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", choices=["rule", "random", "brake", "throttle"], default="rule")
    rule = RuleDriverParams()
    ap.add_argument("--corridor-margin", type=float, default=rule.corridor_margin_m,
                    help="rule policy: metres beyond the car's half width each side")
    ap.add_argument("--predict-s", type=float, default=rule.predict_s,
                    help="rule policy: also look where pedestrians will be this much later")
    args = ap.parse_args(argv)
    rule = RuleDriverParams(corridor_margin_m=args.corridor_margin, predict_s=args.predict_s)
    policy = {
        "rule": lambda: rule_based_policy(rule),
        "random": random_policy,
        "brake": lambda: constant_policy(0),
        "throttle": lambda: constant_policy(3),
    }[args.policy]()
    for name in args.scenario:
        env, params = make(name)
        res = evaluate(env, params, policy, jax.random.key(args.seed), args.episodes)
        label = f"{name} ({args.policy} policy, seed {args.seed}"
        if args.policy == "rule":
            label += f", corridor_margin_m={rule.corridor_margin_m}, predict_s={rule.predict_s}"
        print(format_summary(label + ")", res.summary()))


if __name__ == "__main__":
    main()
