"""Throughput of the jitted Double DQN / PER trainer against a plain loop, and of the sum tree.
Not a test.

(a) Jitted trainer: ``make_train(config).run_chunk``, one ``lax.scan`` over iterations (each:
    ``num_envs`` env steps, replay add, one prioritized Double DQN update). Timed on the second
    call (compiled).
(b) Plain loop of the usual kind, same env, network, replay and update: a Python loop over
    iterations calling separately jitted functions (act, vectorized env step, replay add,
    update; buffers donated so no copies are made), as in a typical hand-written DQN loop.
(c) Sum tree: batched add (``num_envs`` items into the 10,000-slot buffer) and stratified
    sample of 32 + priority update, each in a jitted scan.

Run: .venv/bin/python benchmarks/bench_train.py [--network light] [--iterations 400] [--out F]
Target: the jitted trainer >= 10x the plain loop in env steps/s and updates/s.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from crowdsim.atomic import write_text  # noqa: E402
from train.config import TrainConfig  # noqa: E402
from train.dqn import Transition, _store, linear_schedule, make_train  # noqa: E402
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
            "env_steps_per_s": n_it * cfg.num_envs / dt,
            "updates_per_s": (int(state.learner.updates) - u0) / dt}


def bench_plain(cfg: TrainConfig, iterations: int) -> dict:
    import crowdsim

    env, params = crowdsim.make(cfg.scenario)
    tr = make_train(cfg)
    state = jax.jit(tr.init)(jax.random.key(0))
    dtype = jnp.dtype(cfg.obs_dtype)
    act = jax.jit(tr.act)
    v_step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    add = jax.jit(tr.replay.add, donate_argnums=0)
    update = jax.jit(tr.update, donate_argnums=(0, 1))

    @jax.jit
    def make_transition(obs, action, reward, info, terminated):
        return Transition(obs=_store(obs, dtype), action=action, reward=reward,
                          next_obs=_store(info["final_observation"], dtype),
                          terminated=terminated)

    learner, replay, obs, env_state = state.learner, state.replay, state.obs, state.env_state
    key = jax.random.key(1)

    def loop(n, learner, replay, obs, env_state, key):
        for it in range(n):
            key, k_act, k_step, k_upd = jax.random.split(key, 4)
            eps = linear_schedule(cfg.eps_start, cfg.eps_end, cfg.eps_decay_steps,
                                  it * cfg.num_envs)
            action = act(learner.params, obs, k_act, eps)
            obs_next, env_state, reward, term, trunc, info = v_step(
                jax.random.split(k_step, cfg.num_envs), env_state, action, params)
            replay = add(replay, make_transition(obs, action, reward, info, term))
            obs = obs_next
            if int(replay.size) >= cfg.learning_starts:
                learner, replay, _ = update(learner, replay, k_upd, jnp.float32(0.5))
        jax.block_until_ready(learner.params)
        return learner, replay, obs, env_state, key

    # Warm up (compile, and fill past learning_starts), then time.
    warm = -(-cfg.learning_starts // cfg.num_envs) + 2
    learner, replay, obs, env_state, key = loop(warm, learner, replay, obs, env_state, key)
    u0 = int(learner.updates)
    t0 = time.perf_counter()
    learner, replay, obs, env_state, key = loop(iterations, learner, replay, obs, env_state, key)
    dt = time.perf_counter() - t0
    return {"seconds": dt, "iterations": iterations,
            "env_steps_per_s": iterations * cfg.num_envs / dt,
            "updates_per_s": (int(learner.updates) - u0) / dt}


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
    ap.add_argument("--network", default="light", choices=["light", "paper"])
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--iterations", type=int, default=400, help="timed iterations of each")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_train.json"))
    args = ap.parse_args()
    n = args.iterations
    cfg = TrainConfig(network=args.network, num_envs=args.num_envs, total_steps=n * args.num_envs,
                      chunk_steps=n * args.num_envs, learning_starts=750)
    if cfg.iterations_per_chunk * cfg.num_envs < cfg.learning_starts:
        raise SystemExit("--iterations: too few to pass learning_starts in the first chunk")
    jitted = bench_jitted(cfg)
    plain = bench_plain(cfg, n)
    tree = bench_tree(cfg.buffer_size, cfg.num_envs, cfg.batch_size)
    ratio = {k: jitted[k] / plain[k] for k in ("env_steps_per_s", "updates_per_s")}
    info = {"python": platform.python_version(), "jax": jax.__version__,
            "backend": jax.default_backend(), "network": args.network,
            "num_envs": args.num_envs}
    print(f"jitted trainer ({args.network}, {args.num_envs} envs): "
          f"{jitted['env_steps_per_s']:.0f} env steps/s, {jitted['updates_per_s']:.1f} updates/s")
    print(f"plain loop:                    {plain['env_steps_per_s']:.0f} env steps/s, "
          f"{plain['updates_per_s']:.1f} updates/s")
    print(f"ratio: {ratio['env_steps_per_s']:.1f}x env steps, {ratio['updates_per_s']:.1f}x "
          "updates (target >= 10x)")
    print(f"sum tree ({cfg.buffer_size} slots): add {tree['add']['items_per_s']:.3g} items/s "
          f"(batches of {cfg.num_envs}); sample+update "
          f"{tree['sample_update']['items_per_s']:.3g} items/s (batches of {cfg.batch_size})")
    write_text(args.out, json.dumps({"machine": info, "jitted": jitted, "plain": plain,
                                     "ratio": ratio, "sum_tree": tree}, indent=2) + "\n")


if __name__ == "__main__":
    main()
