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
(e) Replay observations: (a) again with ``replay_obs="compact"`` (train.compact: the replay
    keeps what the pedestrians write, the grid is rebuilt in the update), beside the grid
    mode, and the replay's bytes per transition of both (and the capacity that fits 2 GiB).
``--config RECIPE.json`` times a recipe (the shipped controller's:
``train/configs/town_stage3_teacher.json``) from random weights: (a) and the plain loops with
its grids in the replay, (e) with the compact replay it trains with.
(f) Roofline: the FLOPs of one update (XLA's cost analysis of the compiled update), the
    update alone timed in a loop, and the rate of a 1024 x 1024 float32 matmul measured in
    the same run: the updates/s this CPU would reach at its matmul rate, against those of the
    update alone and in the trainer.

"env steps" are decisions (transitions); with ``--action-repeat k`` each is k simulator frames.

Run: .venv/bin/python benchmarks/bench_train.py [--config RECIPE.json] [--network small]
     [--num-envs 8] [--action-repeat 3] [--iterations 250] [--plain-steps 600] [--updates 200]
     [--out F]
Target: the jitted trainer >= 10x the plain loop (b) in env steps/s and updates/s.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from common import matmul_rate  # noqa: E402

from crowdsim.atomic import write_text  # noqa: E402
from crowdsim.observation import ObsConfig  # noqa: E402
from crowdsim.paths import check_or_exit, input_file, output_file  # noqa: E402
from train.config import TrainConfig, load_config  # noqa: E402
from train.dqn import (  # noqa: E402
    Transition,
    _store,
    guide_needed,
    linear_schedule,
    make_env,
    make_guide,
    make_labeller,
    make_train,
    teacher_fields,
    window_fields,
)
from train.replay import PrioritizedReplay, item_bytes, max_capacity  # noqa: E402

GIB = 2**30


def bench_jitted(cfg: TrainConfig):
    """(figures, trainer, state after the timed chunk) of the jitted trainer (a)."""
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
            "updates_per_s": (int(state.learner.updates) - u0) / dt}, tr, state


def replay_footprint(tr, budget_bytes: int = 2 * GIB) -> dict:
    """Bytes per stored transition of the trainer's replay (its storage, from the shapes of
    its init) and the capacity whose storage and sum tree fit in `budget_bytes`."""
    storage = jax.eval_shape(tr.init, jax.random.key(0)).replay.storage
    one = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), storage)
    per = item_bytes(one)
    return {"bytes_per_transition": per, "obs_bytes": item_bytes(one.obs),
            "budget_bytes": budget_bytes, "max_capacity": max_capacity(per, budget_bytes)}


def bench_update(tr, state, n: int, rounds: int = 3) -> dict:
    """The update alone (f): its FLOPs from XLA's cost analysis, and the best of `rounds`
    rounds of `n` calls timed (the first calls in a process run several times slower)."""
    upd = jax.jit(tr.update, donate_argnums=(0, 1))
    beta = jnp.float32(0.5)
    compiled = upd.lower(state.learner, state.replay, jax.random.key(0), beta).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
    learner, replay = state.learner, state.replay
    best = float("inf")
    for r in range(rounds):
        keys = jax.random.split(jax.random.key(r), n)
        t0 = time.perf_counter()
        for k in keys:
            learner, replay, _ = compiled(learner, replay, k, beta)
        jax.block_until_ready(learner)
        best = min(best, time.perf_counter() - t0)
    return {"flops_per_update": flops, "updates": n, "seconds": best, "updates_per_s": n / best}


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else what platform says."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _guide_of(cfg: TrainConfig, env):
    """The jitted batched creeping guide the trainer consults at every step, for exploration
    and for the teacher's labels where they read it (None when neither does), on `env` (the
    plain loops' env: a mixed-world one for a town recipe), so that the plain loops do the
    same work."""
    if not guide_needed(cfg):
        return lambda states, params: None
    return jax.jit(jax.vmap(make_guide(cfg, env), in_axes=(0, None)))


def _teacher_of(cfg: TrainConfig, env):
    """The jitted batched teacher labels the trainer stores with every transition
    (:func:`train.dqn.make_labeller`); None without a teacher."""
    labeller = make_labeller(cfg, env)
    if labeller is None:
        return lambda states, params, guide, town: None
    return jax.jit(labeller)


def _exploring(cfg: TrainConfig, guide):
    """The guide's actions as the trainer's exploration takes them: none without the guide."""
    return guide if cfg.guide_prob > 0 else None


def _plain_parts(cfg: TrainConfig):
    env, params = make_env(cfg)
    tr = make_train(cfg)
    state = jax.jit(tr.init)(jax.random.key(0))
    dtype = jnp.dtype(cfg.obs_dtype)

    @jax.jit
    def make_transition(obs, action, reward, info, terminated, truncated, iteration, teacher):
        return Transition(obs=_store(obs, dtype), action=action, reward=reward,
                          next_obs=_store(info["final_observation"], dtype),
                          terminated=terminated, collided=terminated & info["collision"],
                          **window_fields(cfg, truncated, iteration),
                          **teacher_fields(cfg, teacher))

    return (env, params, tr, state, make_transition,
            jax.jit(tr.replay.add, donate_argnums=0), jax.jit(tr.update, donate_argnums=(0, 1)))


def bench_plain_single(cfg: TrainConfig, n_steps: int) -> dict:
    """(b): one env, a Python loop over its steps, an update every num_envs steps."""
    env, params, tr, state, make_transition, add, update = _plain_parts(cfg)
    act = jax.jit(tr.act)
    guide, teacher = _guide_of(cfg, env), _teacher_of(cfg, env)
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
            state1 = batch1(env_state)
            g = guide(state1, params)
            action = act(learner.params, batch1(obs), k_act, eps, _exploring(cfg, g))[0]
            obs_next, env_state, reward, term, trunc, info = step(k_step, env_state, action,
                                                                  params)
            label = teacher(state1, params, g, batch1(info.get("town", jnp.zeros((), bool))))
            replay = add(replay, batch1(make_transition(
                obs, action, reward, info, term, trunc, t,
                None if label is None else label[0])))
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
    guide, teacher = _guide_of(cfg, env), _teacher_of(cfg, env)
    v_step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    learner, replay, obs, env_state = state.learner, state.replay, state.obs, state.env_state
    key = jax.random.key(1)

    def loop(n, learner, replay, obs, env_state, key):
        for it in range(n):
            key, k_act, k_step, k_upd = jax.random.split(key, 4)
            eps = linear_schedule(cfg.eps_start, cfg.eps_end, cfg.eps_decay_steps,
                                  it * cfg.num_envs)
            g = guide(env_state, params)
            action = act(learner.params, obs, k_act, eps, _exploring(cfg, g))
            obs_next, next_state, reward, term, trunc, info = v_step(
                jax.random.split(k_step, cfg.num_envs), env_state, action, params)
            label = teacher(env_state, params, g,
                            info.get("town", jnp.zeros(cfg.num_envs, bool)))
            env_state = next_state
            replay = add(replay, make_transition(obs, action, reward, info, term, trunc,
                                                 it, label))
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
    ap.add_argument("--config", type=Path, help="a recipe JSON (train/configs/*.json) to time "
                    "instead of the default config, e.g. the shipped controller's "
                    "train/configs/town_stage3_batch128.json")
    ap.add_argument("--network", choices=["small", "light", "paper"],
                    help="default: the config's (small)")
    ap.add_argument("--num-envs", type=int, help="default: the config's (8)")
    ap.add_argument("--action-repeat", type=int, help="default: the config's (3)")
    ap.add_argument("--iterations", type=int, default=250,
                    help="timed iterations of the jitted trainer and of loop (c)")
    ap.add_argument("--plain-steps", type=int, default=600, help="timed env steps of loop (b)")
    ap.add_argument("--updates", type=int, default=200, help="timed calls of the update (f)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_train.json"))
    args = ap.parse_args()
    check_or_exit(output_file, "--out", args.out)  # before any measurement
    if args.config is not None:
        check_or_exit(input_file, "--config", args.config)
    base = load_config(args.config) if args.config is not None else TrainConfig()
    chosen = {k: getattr(args, k) for k in ("network", "num_envs", "action_repeat")
              if getattr(args, k) is not None}
    base = dataclasses.replace(base, **chosen)
    n = args.iterations
    # Where training starts from is not what is timed: random weights, no init_controller.
    # (a) and the plain loops store grids, (e) the compact replay, whatever the recipe says.
    cfg = dataclasses.replace(base, total_steps=n * base.num_envs,
                              chunk_steps=n * base.num_envs, learning_starts=750,
                              init_controller="", replay_obs="grid")
    if cfg.iterations_per_chunk * cfg.num_envs < cfg.learning_starts:
        raise SystemExit("--iterations: too few to pass learning_starts in the first chunk")
    machine = {"python": platform.python_version(), "jax": jax.__version__,
               "backend": jax.default_backend(), "cpu": cpu_model(),
               "cpu_count": os.cpu_count(), "load_average_1_5_15": list(os.getloadavg())}
    sizes = {"config": str(args.config) if args.config else "defaults",
             "town_fraction": cfg.town_fraction, "network": cfg.network, "num_envs": cfg.num_envs,
             "action_repeat": cfg.action_repeat, "batch_size": cfg.batch_size,
             "buffer_size": cfg.buffer_size, "updates_per_iteration": cfg.updates_per_iteration,
             "reward": cfg.reward, "scenario": cfg.scenario, "obs_dtype": cfg.obs_dtype,
             "grid_layers": ObsConfig(subcell=cfg.obs_subcell, velocity=cfg.obs_velocity,
                                      path=cfg.obs_path).n_layers,
             "compact_slots": cfg.compact_slots}
    print(f"machine: {machine}")
    print(f"sizes: {sizes}")
    jitted, tr_grid, state_grid = bench_jitted(cfg)
    cfg_compact = dataclasses.replace(cfg, replay_obs="compact")
    compact, tr_compact, state_compact = bench_jitted(cfg_compact)
    footprint = {"grid": replay_footprint(tr_grid), "compact": replay_footprint(tr_compact)}
    rate = matmul_rate()
    updates = {"grid": bench_update(tr_grid, state_grid, args.updates),
               "compact": bench_update(tr_compact, state_compact, args.updates)}
    del state_grid, state_compact  # (donated to the update loops)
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
    print(row(f"(e) jitted trainer, compact replay (K <= {cfg.compact_slots})", compact))
    ratio_compact = {k: compact[k] / jitted[k] for k in keys}
    print(f"ratio (e)/(a), compact/grid: {ratio_compact['env_steps_per_s']:.2f}x env steps/s, "
          f"{ratio_compact['updates_per_s']:.2f}x updates/s")
    for mode, fp in footprint.items():
        print(f"replay {mode:8s}: {fp['bytes_per_transition']:6d} B per transition "
              f"({fp['obs_bytes']} B per observation, two stored), "
              f"{fp['max_capacity']:,} transitions fit in {fp['budget_bytes'] / GIB:.0f} GiB")
    print(f"matmul 1024 x 1024 float32: {rate / 1e9:.1f} GFLOP/s")
    for mode, u in updates.items():
        bound = rate / u["flops_per_update"]
        in_trainer = (compact if mode == "compact" else jitted)["updates_per_s"]
        print(f"roofline {mode:8s}: {u['flops_per_update'] / 1e6:.1f} MFLOP per update (batch "
              f"{cfg.batch_size}) -> {bound:.0f} updates/s at the matmul rate; update alone "
              f"{u['updates_per_s']:.0f}/s ({100 * u['updates_per_s'] / bound:.0f}% of it), "
              f"in the trainer {in_trainer:.0f}/s")
    print(f"ratio (a)/(b): {ratio['env_steps_per_s']:.1f}x env steps/s, "
          f"{ratio['updates_per_s']:.1f}x updates/s (target >= 10x); "
          f"(a)/(c): {ratio_vec['env_steps_per_s']:.1f}x, {ratio_vec['updates_per_s']:.1f}x")
    print(f"sum tree ({cfg.buffer_size} slots): add {tree['add']['items_per_s']:.3g} items/s "
          f"(batches of {cfg.num_envs}); sample+update "
          f"{tree['sample_update']['items_per_s']:.3g} items/s (batches of {cfg.batch_size})")
    write_text(args.out, json.dumps({"machine": machine, "sizes": sizes, "jitted": jitted,
                                     "plain_single_env": plain, "plain_vectorised": vec,
                                     "ratio_vs_plain": ratio, "ratio_vs_vectorised": ratio_vec,
                                     "sum_tree": tree, "jitted_compact": compact,
                                     "ratio_compact_vs_grid": ratio_compact,
                                     "replay": footprint, "matmul_flops_per_s": rate,
                                     "update_alone": updates}, indent=2) + "\n")


if __name__ == "__main__":
    main()
