"""Host side of a training run: chunks of the jitted trainer, metrics, checkpoints, figures.

``run(config, out_dir)`` trains ``config.num_seeds`` agents at once (``vmap`` over seeds) and
writes into ``out_dir`` (each file atomically):

- ``config.json`` the resolved config;
- ``metrics.jsonl`` one record per chunk and seed (env steps, episodes, mean return, success
  and collision fractions of the episodes that ended in the chunk, mean loss, epsilon, ...);
- ``learning_curve.png`` mean episode return and success fraction against env steps;
- ``checkpoints/`` orbax checkpoints of the whole state every ``checkpoint_every_chunks``;
- ``snapshots/iterNNNNNNNN_seedS.msgpack`` / ``.json`` each seed's online network at each of
  those checkpoints, as controllers (``python -m train.select`` picks one by validation);
- ``controller.msgpack`` / ``.json`` the final online network of seed 0 (or ``export_seed``).

With weight averaging (``average_decay > 0``) the snapshots and the controller are each seed's
averaged network, and ``online/snapshots/`` holds the online networks beside them (so
``python -m train.select RUN/online`` judges the run without the average).

With ``resume=True`` the run continues from the latest checkpoint (the config must match) and
ends with the same parameters as a run that was never interrupted.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from crowdsim.atomic import save_figure, write_text
from train.checkpoint import Checkpointer
from train.config import TrainConfig
from train.controller import save_controller
from train.dqn import ChunkMetrics, TrainState, make_train


def chunk_records(m: ChunkMetrics, chunk: int) -> list[dict]:
    """One JSON-ready record per seed of a chunk's metrics (leading axis: seeds)."""
    m = jax.tree.map(np.asarray, m)
    out = []
    for s in range(m.env_steps.shape[0]):
        eps = int(m.episodes[s])
        n_upd = int(m.n_updates[s])

        def frac(x, n):
            return float(x) / n if n else math.nan

        out.append({
            "chunk": chunk,
            "seed_index": s,
            "env_steps": int(m.env_steps[s]),
            "updates": int(m.updates[s]),
            "episodes": eps,
            "mean_return": frac(m.return_sum[s], eps),
            "success_rate": frac(m.successes[s], eps),
            "collision_rate": frac(m.collisions[s], eps),
            "town_episodes": int(m.town_episodes[s]),
            # None, not NaN, without town episodes: a resumed run reads back what it wrote
            "town_collision_rate": (int(m.town_collisions[s]) / int(m.town_episodes[s])
                                    if int(m.town_episodes[s]) else None),
            "mean_loss": frac(m.loss_sum[s], n_upd),
            "mean_q": frac(m.q_sum[s], n_upd),
            "epsilon": float(m.epsilon[s]),
            "beta": float(m.beta[s]),
            # stored transitions that dropped pedestrians (replay_obs "compact": K too small)
            "overflowed": int(m.overflowed[s]),
            # the constrained objective's Lagrange multiplier (units of the best return)
            "collision_multiplier": float(m.collision_multiplier[s]),
        })
    return out


def _jsonl(records: list[dict]) -> str:
    # NaN is not JSON: write null.
    def clean(r):
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()}

    return "".join(json.dumps(clean(r)) + "\n" for r in records)


def plot_learning_curve(records: list[dict], path: str | Path, title: str = "") -> None:
    """Mean episode return, success and collision fractions per chunk against env steps, one
    line per seed; and the collision multiplier where the objective is constrained."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("mean_return", "mean episode return"),
              ("success_rate", "success fraction (per chunk)"),
              ("collision_rate", "collision fraction (per chunk)")]
    if any(r.get("collision_multiplier") for r in records):
        panels.append(("collision_multiplier", "collision multiplier (x best return)"))
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.6))
    seeds = sorted({r["seed_index"] for r in records})
    for s in seeds:
        rs = [r for r in records if r["seed_index"] == s]
        x = [r["env_steps"] for r in rs]
        for ax, (key, _) in zip(axes, panels):
            y = [np.nan if r.get(key) is None else r[key] for r in rs]
            ax.plot(x, y, label=f"seed {s}")
    for ax, (_, label) in zip(axes, panels):
        ax.set_ylabel(label)
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def run(config: TrainConfig, out_dir: str | Path, resume: bool = False, env=None,
        env_params=None, progress: Callable[[dict], None] | None = None,
        max_chunks: int | None = None, command: str = "", export_seed: int = 0,
        make_figure: bool = True) -> tuple[TrainState, list[dict]]:
    """Train per `config` into `out_dir`; returns (final state, batched over seeds; records).

    `progress(record)` is called after every chunk with the seed-mean record. `max_chunks`
    stops after that many chunks of this call (used to test resuming a cut run).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.json"
    if resume and cfg_path.exists():
        saved = json.loads(cfg_path.read_text())
        if saved != json.loads(config.to_json()):
            diff = sorted(k for k in saved if saved.get(k) != config.to_dict().get(k))
            raise ValueError(f"resume: config differs from the saved run in {diff}")
    write_text(cfg_path, config.to_json())

    trainer, init, chunk_fn = _compiled(config, env, env_params)
    keys = jax.random.split(jax.random.key(config.seed), config.num_seeds)
    state = init(keys)
    if config.init_controller:
        state = start_from_controller(state, config)
    records: list[dict] = []
    ckpt = Checkpointer(out / "checkpoints") if config.checkpoint_every_chunks else None
    start = 0
    if resume and ckpt is not None and ckpt.latest_step() is not None:
        state = ckpt.restore(state)
        start = int(np.asarray(state.iteration)[0]) // config.iterations_per_chunk
        metrics_path = out / "metrics.jsonl"
        if metrics_path.exists():
            records = [json.loads(line) for line in metrics_path.read_text().splitlines()]
            records = [r for r in records if r["chunk"] < start]
    done_here = 0
    try:
        for chunk in range(start, config.num_chunks):
            if max_chunks is not None and done_here >= max_chunks:
                break
            state, m = chunk_fn(state)
            new = chunk_records(m, chunk)
            records += new
            write_text(out / "metrics.jsonl", _jsonl(records))
            done_here += 1
            if ckpt is not None and ((chunk + 1) % config.checkpoint_every_chunks == 0
                                     or chunk + 1 == config.num_chunks):
                iteration = int(np.asarray(state.iteration)[0])
                ckpt.save(iteration, state)
                name = f"iter{iteration:08d}_seed{{}}.msgpack"
                for s in range(config.num_seeds):
                    _export(trainer, config, state, s, command,
                            out / "snapshots" / name.format(s))
                    if config.average_decay > 0:
                        _export(trainer, config, state, s, command,
                                out / "online" / "snapshots" / name.format(s), online=True)
            if progress is not None:
                progress(_seed_mean(new))
    finally:
        if ckpt is not None:
            ckpt.close()
    finished = int(np.asarray(state.iteration)[0]) >= config.total_iterations
    if finished:
        _export(trainer, config, state, export_seed, command, out / "controller.msgpack")
    if make_figure and records:
        plot_learning_curve(records, out / "learning_curve.png",
                            f"Double DQN / PER on {config.scenario} ({config.network} network)")
    return state, records


def start_from_controller(state: TrainState, config: TrainConfig) -> TrainState:
    """`state` (batched over seeds) with the network of ``config.init_controller`` as every
    seed's online and target network and a fresh optimiser state. A "small" controller can
    start a "small_safe" network: its weights fill the patch layer and the task head, and the
    safety critic keeps its fresh initialisation (each seed's own). ValueError when the
    controller's network or grid differs from the config's."""
    from train.controller import load_controller
    from train.dqn import make_optimizer

    ctrl = load_controller(config.init_controller)
    grows_critic = ctrl.network_name == "small" and config.network == "small_safe"
    if ctrl.network_name != config.network and not grows_critic:
        raise ValueError(f"init_controller: {config.init_controller!r} is a "
                         f"{ctrl.network_name!r} network; the config trains {config.network!r}")
    n = config.num_seeds
    fresh = state.learner.params["params"]
    theirs = ctrl.params["params"]
    ours_shapes = jax.tree.map(lambda x: x.shape[1:], {k: fresh[k] for k in theirs
                                                        if k in fresh})
    theirs_shapes = jax.tree.map(lambda x: x.shape, dict(theirs))
    if ours_shapes != theirs_shapes:  # also when the controller has parts the network lacks
        raise ValueError(f"init_controller: {config.init_controller!r} has parameter shapes "
                         f"{theirs_shapes}, the config's network {ours_shapes} (another grid?)")
    loaded = {k: jax.tree.map(lambda x: jax.numpy.repeat(x[None], n, axis=0), theirs[k])
              for k in theirs}
    # A buffer of each for the online, target and averaged networks: the chunk donates its
    # state, and a buffer cannot be donated twice.
    params, target, average = ({"params": {k: jax.tree.map(jax.numpy.copy,
                                                           loaded.get(k, fresh[k]))
                                           for k in fresh}} for _ in range(3))
    opt_state = jax.vmap(make_optimizer(config).init)(params)
    learner = state.learner.replace(params=params, target_params=target, opt_state=opt_state,
                                    average_params=average)
    return state.replace(learner=learner)


def _export(trainer, config: TrainConfig, state: TrainState, seed: int, command: str,
            path: Path, online: bool = False) -> None:
    """Write seed `seed`'s network of the (seed-batched) `state` as a controller: its
    averaged network with ``config.average_decay > 0`` unless `online`, else its online one."""
    averaged = config.average_decay > 0 and not online
    learner = state.learner
    params = jax.tree.map(lambda x: x[seed], learner.average_params if averaged
                          else learner.params)
    obs0 = jax.tree.map(lambda x: x[seed, 0], state.obs)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_controller(path, config.network, params, {
        "n_actions": int(trainer.network.n_actions),
        "grid_shape": list(jax.eval_shape(trainer.to_grid, obs0).grid.shape),
        "config": config.to_dict(),
        "command": command,
        "seed_index": seed,
        "iteration": int(np.asarray(state.iteration)[seed]),
        "env_steps": int(np.asarray(state.iteration)[seed]) * config.num_envs,
        "action_repeat": int(config.action_repeat),
        "weights": "average" if averaged else "online",
    })


_CACHE: dict = {}


def _compiled(config: TrainConfig, env, env_params):
    """(trainer, jitted vmapped init, jitted vmapped run_chunk), reused for an equal config and
    the same env objects (a resumed run in the same process does not compile again)."""
    key = (config.to_json(), id(env), id(env_params))
    if key not in _CACHE:
        trainer = make_train(config, env, env_params)
        _CACHE.clear()  # keep one: the compiled chunk holds large buffers alive
        _CACHE[key] = (trainer, jax.jit(jax.vmap(trainer.init)),
                       jax.jit(jax.vmap(trainer.run_chunk), donate_argnums=0))
    return _CACHE[key]


def _seed_mean(records: list[dict]) -> dict:
    """The mean over seeds of each numeric field (nan-aware)."""
    out = dict(records[0])
    for k, v in out.items():
        if isinstance(v, float):
            vals = [r[k] for r in records if not math.isnan(r[k])]
            out[k] = float(np.mean(vals)) if vals else math.nan
    return out
