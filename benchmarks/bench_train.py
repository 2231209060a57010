"""Throughput of the jitted Double DQN / PER trainer against a plain loop, and of the sum tree.
Not a test.

(a) Jitted trainer: ``make_train(config).run_chunk``, one ``lax.scan`` over iterations (each:
    ``num_envs`` env steps of the vmapped env, replay add, ``updates_per_iteration``
    prioritized Double DQN updates). Timed on the second call (compiled, past learning_starts).
(b) Plain loop of the usual kind: ONE env stepped from a Python loop (jitted single-env step),
    jitted epsilon-greedy act on a batch of one (with the jitted exploration guide), jitted add
    of one transition to the same PER buffer, and a jitted update every ``num_envs`` env
    steps, i.e. the same number of updates per env step as (a) (same network, env, reward,
    decision interval, replay and update).
(c) For reference: the same Python loop but stepping the ``num_envs`` envs as one vmapped call
    per iteration (what the trainer's scan body does, without the scan): it shows how much of
    (a)'s gain comes from vectorising the envs and how much from leaving Python.
(d) Sum tree: batched add (``num_envs`` items into the buffer) and stratified sample of a batch
    + priority update, each in a jitted scan.

"env steps" are decisions (transitions); with ``--action-repeat k`` each is k simulator frames.

Run: .venv/bin/python benchmarks/bench_train.py [--network small] [--num-envs 8]
     [--action-repeat 3] [--iterations 250] [--plain-steps 600] [--out F]
Target: the jitted trainer >= 10x the plain loop (b) in env steps/s and updates/s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from crowdsim.atomic import write_text  # noqa: E402
from crowdsim.paths import check_or_exit, output_file
from train.config import TrainConfig  # noqa: E402
from train.dqn import (  # noqa: E402
    Transition,
    _store,
    linear_schedule,
    make_env,
    make_guide,
    make_train,
)
from train.replay import PrioritizedReplay  # noqa: E402


def bench_jitted(cfg: TrainConfig) -> dict:
    tr = make_train(cfg)
    chunk = jax.jit(tr.run_chunk, donate_argnums=0)
    state = jax.jit(tr.init)(jax.random.key(0))
    t0 = time.perf_counter()
    state, m = chunk(state)  # fills past learning_starts, compiles
    jax.block_until_ready(state)
    first = time.perf_counter() - t0
    u0 = int(state.learner.updates)
    t0 = time.perf_counter()
    state, m = chunk(state)
    jax.block_until_ready(state)
    dt = time.perf_counter() - t0
    n_it = cfg.iterations_per_chunk
    return {"seconds": dt, "compile_and_first_s": first, "iterations": n_it,
            "env_steps": n_it * cfg.num_envs, "updates": int(state.learner.updates) - u0,
            "env_steps_per_s": n_it * cfg.num_envs / dt,
            "updates_per_s": (int(state.learner.updates) - u0) / dt}


def _guide_of(cfg: TrainConfig):
    """The jitted batched exploration guide the trainer consults at every step (None when
    ``guide_prob`` is 0), so that the plain loops do the same work."""
    if cfg.guide_prob == 0:
        return lambda states, params: None
    return jax.jit(jax.vmap(make_guide(cfg), in_axes=(0, None)))


def _plain_parts(cfg: TrainConfig):
    env, params = make_env(cfg)
    tr = make_train(cfg)
    state = jax.jit(tr.init)(jax.random.key(0))
    dtype = jnp.dtype(cfg.obs_dtype)

    @jax.jit
    def make_transition(obs, action, reward, info, terminated):
        return Transition(obs=_store(obs, dtype), action=action, reward=reward,
                          next_obs=_store(info["final_observation"], dtype),
                          terminated=terminated)

    return (env, params, tr, state, make_transition,
            jax.jit(tr.replay.add, donate_argnums=0), jax.jit(tr.update, donate_argnums=(0, 1)))


def bench_plain_single(cfg: TrainConfig, n_steps: int) -> dict:
    """(b): one env, a Python loop over its steps, an update every num_envs steps."""
    env, params, tr, state, make_transition, add, update = _plain_parts(cfg)
    act = jax.jit(tr.act)
    guide = _guide_of(cfg)
    step = jax.jit(env.step)
    obs, env_state = jax.jit(env.reset)(jax.random.key(2), params)
    learner, replay = state.learner, state.replay
    key = jax.random.key(1)
    every = cfg.num_envs // cfg.updates_per_iteration if cfg.updates_per_iteration <= cfg.num_envs \
        else 1
    per_call = max(1, cfg.updates_per_iteration // cfg.num_envs)

    def batch1(x):
        return jax.tree.map(lambda a: a[None], x)

    def loop(n, t0_step, learner, replay, obs, env_state, key):
        for t in range(t0_step, t0_step + n):
            key, k_act, k_step, k_upd = jax.random.split(key, 4)
            eps = linear_schedule(cfg.eps_start, cfg.eps_end, cfg.eps_decay_steps, t)
            action = act(learner.params, batch1(obs), k_act, eps,
                         guide(batch1(env_state), params))[0]
            obs_next, env_state, reward, term, trunc, info = step(k_step, env_state, action,
                                                                  params)
            replay = add(replay, batch1(make_transition(obs, action, reward, info, term)))
            obs = obs_next
            if (t + 1) % every == 0 and int(replay.size) >= cfg.learning_starts:
                for k in jax.random.split(k_upd, per_call):
                    learner, replay, _ = update(learner, replay, k, jnp.float32(0.5))
        jax.block_until_ready(learner.params)
        return learner, replay, obs, env_state, key

    # Warm up (compile, and fill past learning_starts), then time.
    warm = cfg.learning_starts + 2 * cfg.num_envs
    learner, replay, obs, env_state, key = loop(warm, 0, learner, replay, obs, env_state, key)
    u0 = int(learner.updates)
    t0 = time.perf_counter()
    learner, replay, obs, env_state, key = loop(n_steps, warm, learner, replay, obs, env_state,
                                                key)
    dt = time.perf_counter() - t0
    upd = int(learner.updates) - u0
    return {"seconds": dt, "env_steps": n_steps, "updates": upd,
            "env_steps_per_s": n_steps / dt, "updates_per_s": upd / dt}


def bench_plain_vectorised(cfg: TrainConfig, iterations: int) -> dict:
    """(c): a Python loop over iterations, each one vmapped step of num_envs envs."""
    env, params, tr, state, make_transition, add, update = _plain_parts(cfg)
    act = jax.jit(tr.act)
    guide = _guide_of(cfg)
    v_step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    learner, replay, obs, env_state = state.learner, state.replay, state.obs, state.env_state
    key = jax.random.key(1)

    def loop(n, learner, replay, obs, env_state, key):
        for it in range(n):
            key, k_act, k_step, k_upd = jax.random.split(key, 4)
            eps = linear_schedule(cfg.eps_start, cfg.eps_end, cfg.eps_decay_steps,
                                  it * cfg.num_envs)
            action = act(learner.params, obs, k_act, eps, guide(env_state, params))
            obs_next, env_state, reward, term, trunc, info = v_step(
                jax.random.split(k_step, cfg.num_envs), env_state, action, params)
            replay = add(replay, make_transition(obs, action, reward, info, term))
            obs = obs_next
            if int(replay.size) >= cfg.learning_starts:
                for k in jax.random.split(k_upd, cfg.updates_per_iteration):
                    learner, replay, _ = update(learner, replay, k, jnp.float32(0.5))
        jax.block_until_ready(learner.params)
        return learner, replay, obs, env_state, key

    warm = -(-cfg.learning_starts // cfg.num_envs) + 2
    learner, replay, obs, env_state, key = loop(warm, learner, replay, obs, env_state, key)
    u0 = int(learner.updates)
    t0 = time.perf_counter()
    learner, replay, obs, env_state, key = loop(iterations, learner, replay, obs, env_state, key)
    dt = time.perf_counter() - t0
    upd = int(learner.updates) - u0
    return {"seconds": dt, "iterations": iterations, "env_steps": iterations * cfg.num_envs,
            "updates": upd, "env_steps_per_s": iterations * cfg.num_envs / dt,
            "updates_per_s": upd / dt}


def bench_tree(capacity: int, add_batch: int, batch: int, n: int = 2000) -> dict:
    buf = PrioritizedReplay(capacity=capacity)
    item = {"a": jnp.zeros((), jnp.int32)}
    st = buf.add(buf.init(item), {"a": jnp.zeros((capacity,), jnp.int32)})
    items = {"a": jnp.arange(add_batch, dtype=jnp.int32)}

    @jax.jit
    def adds(st):
        return jax.lax.scan(lambda s, _: (buf.add(s, items), None), st, None, length=n)[0]

    @jax.jit
    def samples(st, key):
        def body(s, k):
            smp = buf.sample(s, k, batch, 0.5)
            return buf.update(s, smp.indices, smp.weights), None

        return jax.lax.scan(body, st, jax.random.split(key, n))[0]

    out = {}
    for name, f, a in (("add", adds, (st,)), ("sample_update", samples, (st, jax.random.key(0)))):
        jax.block_until_ready(f(*a))
        t0 = time.perf_counter()
        jax.block_until_ready(f(*a))
        dt = time.perf_counter() - t0
        per = add_batch if name == "add" else batch
        out[name] = {"calls_per_s": n / dt, "items_per_s": n * per / dt}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--network", default=TrainConfig().network, choices=["small", "light", "paper"])
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--action-repeat", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=250,
                    help="timed iterations of the jitted trainer and of loop (c)")
    ap.add_argument("--plain-steps", type=int, default=600, help="timed env steps of loop (b)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_train.json"))
    args = ap.parse_args()
    check_or_exit(output_file, "--out", args.out)  # before any measurement
    n = args.iterations
    cfg = TrainConfig(network=args.network, num_envs=args.num_envs,
                      action_repeat=args.action_repeat, total_steps=n * args.num_envs,
                      chunk_steps=n * args.num_envs, learning_starts=750)
    if cfg.iterations_per_chunk * cfg.num_envs < cfg.learning_starts:
        raise SystemExit("--iterations: too few to pass learning_starts in the first chunk")
    machine = {"python": platform.python_version(), "jax": jax.__version__,
               "backend": jax.default_backend(), "cpu": platform.processor() or platform.machine(),
               "cpu_count": os.cpu_count(), "load_average_1_5_15": list(os.getloadavg())}
    sizes = {"network": cfg.network, "num_envs": cfg.num_envs,
             "action_repeat": cfg.action_repeat, "batch_size": cfg.batch_size,
             "buffer_size": cfg.buffer_size, "updates_per_iteration": cfg.updates_per_iteration,
             "reward": cfg.reward, "scenario": cfg.scenario}
    print(f"machine: {machine}")
    print(f"sizes: {sizes}")
    jitted = bench_jitted(cfg)
    plain = bench_plain_single(cfg, args.plain_steps)
    vec = bench_plain_vectorised(cfg, n)
    tree = bench_tree(cfg.buffer_size, cfg.num_envs, cfg.batch_size)
    keys = ("env_steps_per_s", "updates_per_s")
    ratio = {k: jitted[k] / plain[k] for k in keys}
    ratio_vec = {k: jitted[k] / vec[k] for k in keys}
    k = cfg.action_repeat

    def row(name, r):
        return (f"{name:44s} {r['env_steps_per_s']:8.1f} env steps/s "
                f"({k * r['env_steps_per_s']:8.1f} frames/s), {r['updates_per_s']:7.1f} updates/s"
                f"  [{r['env_steps']} steps, {r['updates']} updates, {r['seconds']:.1f} s]")

    print(row(f"(a) jitted trainer, {cfg.num_envs} envs, one lax.scan", jitted))
    print(row("(b) plain loop, 1 env, update every "
              f"{cfg.num_envs // cfg.updates_per_iteration} steps", plain))
    print(row(f"(c) plain loop, {cfg.num_envs} vmapped envs (reference)", vec))
    print(f"ratio (a)/(b): {ratio['env_steps_per_s']:.1f}x env steps/s, "
          f"{ratio['updates_per_s']:.1f}x updates/s (target >= 10x); "
          f"(a)/(c): {ratio_vec['env_steps_per_s']:.1f}x, {ratio_vec['updates_per_s']:.1f}x")
    print(f"sum tree ({cfg.buffer_size} slots): add {tree['add']['items_per_s']:.3g} items/s "
          f"(batches of {cfg.num_envs}); sample+update "
          f"{tree['sample_update']['items_per_s']:.3g} items/s (batches of {cfg.batch_size})")
    write_text(args.out, json.dumps({"machine": machine, "sizes": sizes, "jitted": jitted,
                                     "plain_single_env": plain, "plain_vectorised": vec,
                                     "ratio_vs_plain": ratio, "ratio_vs_vectorised": ratio_vec,
                                     "sum_tree": tree}, indent=2) + "\n")


if __name__ == "__main__":
    main()
