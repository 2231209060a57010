"""The trainer on crowdsim's intersection env, the exported controller, Table V evaluation."""

import dataclasses
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import crowdsim
from train import evaluate as ev
from train.config import TrainConfig
from train.controller import Controller, load_controller, save_controller
from train.run import run

# A short run on the 3-way intersection: two chunks, a checkpoint after each, the shipped
# recipe's action repeat and grid (the paper's 3 layers, the sub-cell offsets and the
# velocities: 7 layers). Every exploratory action is the guide's, with a gap and a prediction
# other than the defaults (epsilon is 1 at the start, as shipped), and the teacher's
# large-margin loss is on. Its one compiled trainer is shared by the tests below (the
# command-line test resumes towards this uninterrupted run; the guide and teacher tests read
# its first transitions; the grid test reads its exported controller).
RUN_CFG = TrainConfig(network="light", num_envs=2, total_steps=64, chunk_steps=32,
                      buffer_size=64, learning_starts=16, batch_size=8, checkpoint_every_chunks=1,
                      obs_subcell=True, obs_velocity=True, guide_prob=1.0, guide_gap_m=2.5,
                      guide_predict_s=0.75, teacher_weight=0.5,
                      teacher_at_intersections="rule")


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """(final state batched over seeds, records, run folder) of RUN_CFG run without
    interruption."""
    out = tmp_path_factory.mktemp("full")
    return (*run(RUN_CFG, out, make_figure=False), out)


def test_trainer_and_evaluation_on_the_intersection(full_run, capsys, monkeypatch):
    cfg = RUN_CFG
    state, records, out_dir = full_run
    # Grids are stored as float16 and restored exactly enough; actions and flags are kept.
    assert state.replay.storage.obs.grid.dtype == jnp.float16
    assert state.replay.storage.obs.grid.shape == (cfg.num_seeds, 64, 7, 40, 30)
    assert (np.asarray(state.replay.size) == 64).all()
    # One update per iteration from the one that fills the buffer to learning_starts on.
    per_chunk, first = cfg.iterations_per_chunk, cfg.learning_starts // cfg.num_envs
    want = [(c + 1) * per_chunk - first + 1 for c in range(cfg.num_chunks)]
    assert [r["updates"] for r in records] == [u for u in want for _ in range(cfg.num_seeds)]
    grid = np.asarray(state.obs.grid)
    np.testing.assert_allclose(grid.astype(np.float16).astype(np.float32), grid, rtol=1e-3,
                               atol=0.07)
    _check_stored_observations(state)
    assert all(np.isfinite(r["mean_loss"]) for r in records)

    # The exported controller (seed 0) acts on its own grid, and is evaluated on it.
    path = out_dir / "controller.msgpack"
    ctrl = load_controller(path)
    assert isinstance(ctrl, Controller) and ctrl.action_repeat == cfg.action_repeat
    env, params = crowdsim.make("intersection-3way")  # the default, 3-layer params
    assert params.obs.n_layers == 3  # evaluate_all starts from these and builds the 7 layers
    params = params.replace(obs=ctrl.grid_config)
    obs, _ = jax.vmap(env.reset, (0, None))(jax.random.split(jax.random.key(1), 3), params)
    a = np.asarray(jax.jit(ctrl.act)(obs))
    assert a.shape == (3,) and ((a >= 0) & (a < 4)).all()

    res = ev.evaluate_all(ctrl, episodes=2, scenarios=("intersection-3way",))
    for pol in ("dqn", "rule"):
        f = res["intersection-3way"][pol]
        assert set(ev.FIELDS) <= set(f) and f["episodes"] == 2
        assert 0.0 <= f["collision_free"] <= 1.0 and 0.0 <= f["success"] <= 1.0
    # The command line prints one JSON object of the same shape (the evaluation itself is the
    # one above, not run again).
    monkeypatch.setattr(ev, "evaluate_all", lambda *a, **k: res)
    assert ev.main(["--episodes", "2", "--json", "--controller", str(path),
                    "--scenario", "intersection-3way", "--policy", "rule"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"intersection-3way"} and set(out["intersection-3way"]) == {"dqn", "rule"}
    want = {k: (None if isinstance(v, float) and np.isnan(v) else v)
            for k, v in res["intersection-3way"]["rule"].items()}  # NaN is written as null
    assert out["intersection-3way"]["rule"] == want
    assert "collision-free" in ev.table(res)


def _check_stored_observations(state):
    """What the replay stored is the env's observation of each transition, rounded to float16
    once. The 32 iterations of 2 envs fill the 64 slots once (slot = 2 x iteration + env), so
    every transition of the run is there. From the run's initial env states, crowdsim's env
    itself (not the trainer's wrapper) replays each env's stored actions, each held for
    action_repeat frames, and builds the grid before and after each in float32: up to the
    first episode end (after it the trainer's auto-reset draws a new episode), the stored
    grids are those, cast by NumPy, and the stored speeds are equal."""
    from crowdsim.observation import ObsConfig
    from train.run import _compiled

    cfg = RUN_CFG
    n_it, n_envs = cfg.iterations_per_chunk * cfg.num_chunks, cfg.num_envs
    assert n_it * n_envs == cfg.buffer_size
    stored = jax.device_get(state.replay.storage)  # leaves [seeds, slots, ...]
    assert stored.obs.grid.dtype == np.float16 and stored.next_obs.grid.dtype == np.float16
    _, init, _ = _compiled(cfg, None, None)  # the run's own init: its initial env states
    first = init(jax.random.split(jax.random.key(cfg.seed), cfg.num_seeds))
    env, params = crowdsim.make(cfg.scenario, obs=ObsConfig(subcell=True, velocity=True))

    def replay_env(inner, actions):  # one env: actions i32[n_it]
        def iteration(inner, a):
            obs0, ended = env.get_obs(inner, params), jnp.asarray(False)
            for _ in range(cfg.action_repeat):
                obs1, inner, _, terminated, info = env.step_env(jax.random.key(0), inner, a,
                                                                params)
                ended = ended | terminated | info["truncated"]
            return inner, (obs0, obs1, ended)

        return jax.lax.scan(iteration, inner, actions)[1]

    actions = stored.action.reshape(cfg.num_seeds, n_it, n_envs).swapaxes(1, 2)
    obs0, obs1, ended = jax.device_get(jax.jit(jax.vmap(jax.vmap(replay_env)))(
        first.env_state.inner, jax.device_put(actions)))  # [seeds, envs, iterations, ...]
    assert obs0.grid.dtype == np.float32
    # Transitions before each env's first episode end, as [seeds, envs, iterations].
    before_end = np.cumsum(ended, axis=-1) == 0
    assert before_end[..., :2].all() and before_end.sum() >= 0.5 * before_end.size

    def by_env(x):  # stored [seeds, slots, ...] -> [seeds, envs, iterations, ...]
        x = x.reshape((cfg.num_seeds, n_it, n_envs) + x.shape[2:])
        return x.swapaxes(1, 2)

    rounded = 0
    for got, want in ((stored.obs, obs0), (stored.next_obs, obs1)):
        got_grid, want_grid = by_env(got.grid)[before_end], want.grid[before_end]
        np.testing.assert_array_equal(got_grid, want_grid.astype(np.float16))
        np.testing.assert_allclose(got_grid.astype(np.float32), want_grid, rtol=2**-11,
                                   atol=2**-24)
        np.testing.assert_array_equal(by_env(got.speed)[before_end], want.speed[before_end])
        rounded += int((want_grid.astype(np.float16) != want_grid).sum())
    assert rounded > 0  # grids with values float16 rounds: the comparison is not 0/1 only


def test_the_command_line_resumes_a_cut_run_with_its_saved_config(full_run, tmp_path, capsys,
                                                                  monkeypatch):
    """A run cut after one of two chunks, continued by ``python -m train --out RUN --resume``
    (no other option: the config is the one saved in RUN), ends with the parameters of the
    uninterrupted run; an option that changes the saved config is refused by name."""
    import train.run as train_run
    from train.__main__ import main

    full, _, _ = full_run
    run(RUN_CFG, tmp_path / "cut", max_chunks=1, make_figure=False)
    assert main(["--out", str(tmp_path / "cut"), "--resume", "--gamma", "0.5"]) == 2
    assert "gamma" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "cut"), "--resume", "--config", "x.json"]) == 2
    assert "--config" in capsys.readouterr().err
    # Count the chunks the resumed run trains, and the iteration each one starts from: it
    # loads the checkpoint written after the first chunk and trains the second only (a
    # resume that restarted from chunk 0 would reach the same parameters, training being
    # deterministic, but in two chunks, the first from iteration 0).
    started = []
    compiled = train_run._compiled

    def counting(config, env, env_params):
        trainer, init, chunk_fn = compiled(config, env, env_params)

        def chunk(state):
            started.append(int(np.asarray(state.iteration)[0]))
            return chunk_fn(state)

        return trainer, init, chunk

    monkeypatch.setattr(train_run, "_compiled", counting)
    assert main(["--out", str(tmp_path / "cut"), "--resume"]) == 0
    assert started == [RUN_CFG.iterations_per_chunk]
    lines = (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()
    seeds = RUN_CFG.num_seeds  # one record per chunk and seed; chunk 1's appended once
    assert [json.loads(x)["chunk"] for x in lines] == [0] * seeds + [1] * seeds
    ctrl = load_controller(tmp_path / "cut" / "controller.msgpack")
    chex.assert_trees_all_equal(ctrl.params, jax.tree.map(lambda x: x[0], full.learner.params))


def test_the_trainer_explores_with_the_guide_and_labels_with_the_teacher(full_run):
    """Epsilon 1 at the first iteration and guide_prob 1: every action of the first iteration
    is the guide's (with the config's gap and prediction) in the initial state, and the
    teacher's label stored with it is the rule driver's action in that state."""
    from train.dqn import make_env
    from train.guide import GuideParams, env_guide
    from train.run import _compiled

    state, _, _ = full_run
    assert RUN_CFG.eps_start == 1.0 and RUN_CFG.guide_prob == 1.0
    _, init, _ = _compiled(RUN_CFG, None, None)  # the run's own init, batched over seeds
    first = init(jax.random.split(jax.random.key(RUN_CFG.seed), RUN_CFG.num_seeds))
    _, params = make_env(RUN_CFG)
    g = GuideParams(gap_m=2.5, predict_s=0.75)
    guide = jax.jit(jax.vmap(jax.vmap(lambda s: env_guide(s, params, g))))
    expect = np.asarray(guide(first.env_state))  # [seeds, envs]
    played = np.asarray(state.replay.storage.action[:, :RUN_CFG.num_envs])  # first iteration
    np.testing.assert_array_equal(played, expect)
    # Each stored transition carries the teacher's (the rule driver's) action for its state.
    from train.teacher import env_teacher

    teacher = jax.jit(jax.vmap(jax.vmap(lambda s: env_teacher(s, params))))
    np.testing.assert_array_equal(
        np.asarray(state.replay.storage.teacher_action[:, :RUN_CFG.num_envs]),
        np.asarray(teacher(first.env_state)))


def _random_light_params(obs):
    """Weights of the light network for observations like `obs`: any will do, so random
    normal ones in the network's own tree, made in NumPy (nothing to compile)."""
    from train.networks import make_network

    template = jax.eval_shape(make_network("light", 4).init, jax.random.key(0), obs)
    rng = np.random.default_rng(0)
    return jax.tree.map(lambda x: (0.1 * rng.standard_normal(x.shape)).astype(x.dtype), template)


def test_controller_action_repeat_meta_and_evaluation(tmp_path):
    """action_repeat (the training interval) and decision_frames (the driving interval) are
    read from the controller's JSON (1 when absent); the evaluation holds each decision for
    decision_frames frames, whatever the training interval was."""
    import crowdsim
    from train.shaping import TrainingEnv

    env, params = crowdsim.make("intersection-3way")
    obs, _ = env.reset(jax.random.key(0), params)
    net_params = _random_light_params(obs)
    plain, rep = tmp_path / "plain.msgpack", tmp_path / "rep.msgpack"
    held = tmp_path / "held.msgpack"
    save_controller(plain, "light", net_params, {"n_actions": 4})
    save_controller(rep, "light", net_params, {"n_actions": 4, "action_repeat": 3})
    save_controller(held, "light", net_params, {"n_actions": 4, "action_repeat": 3,
                                                "decision_frames": 3})
    assert (load_controller(plain).action_repeat, load_controller(plain).decision_frames) == (1, 1)
    trained_at_3 = load_controller(rep)
    assert (trained_at_3.action_repeat, trained_at_3.decision_frames) == (3, 1)
    ctrl = load_controller(held)
    assert ctrl.decision_frames == 3 and trained_at_3.deciding_every(3).decision_frames == 3
    with pytest.raises(ValueError, match="decision_frames.*0"):
        trained_at_3.deciding_every(0)
    # Trained at 3 frames, driving at every frame: the evaluation of one decision per frame.
    every = ev.evaluate_controller(trained_at_3, env, params, jax.random.key(5), episodes=2)
    one = ev.evaluate_held(env, params.replace(obs=trained_at_3.grid_config),
                           trained_at_3.policy(), jax.random.key(5), 2, action_repeat=1)
    np.testing.assert_array_equal(every.episode_length, one.episode_length)
    np.testing.assert_array_equal(every.collision, one.collision)
    np.testing.assert_array_equal(every.min_distance_m, one.min_distance_m)
    res = ev.evaluate_controller(ctrl, env, params, jax.random.key(5), episodes=2)
    assert res.n_episodes == 2
    # Same figures as stepping the action-repeat env by hand for its first episode.
    wrapped = TrainingEnv(env, 3, reward="env")
    key = jax.random.fold_in(jax.random.key(5), 0)
    k_reset, k_loop = jax.random.split(key)
    o, s = wrapped.reset(k_reset, params)
    # The step keys of evaluate's loop (the second half of a split of each loop key), as
    # NumPy key data: one row per step.
    step_keys = np.asarray(jax.jit(lambda k: jax.random.key_data(jax.vmap(
        lambda kk: jax.random.split(kk)[1])(jax.random.split(k, 225))))(k_loop))
    step = jax.jit(lambda kd, s, a: wrapped.step(jax.random.wrap_key_data(kd), s, a, params))
    act = jax.jit(ctrl.act)
    for k_step in step_keys:
        o, s, _, _, _, info = step(k_step, s, act(o))
        if bool(info["done"]):
            break
    assert bool(info["done"])
    assert int(info["episode_length"]) == int(res.episode_length[0])
    assert bool(info["collision"]) == bool(res.collision[0])


def test_subcell_grid_from_config_to_controller_to_drivers(full_run, tmp_path):
    """obs_subcell trains on the 5-layer grid, 7 with obs_velocity; the exported controller
    knows it, and the intersection evaluation (in the trainer test above) and the town driver
    build that grid for it (the 3-layer one otherwise)."""
    from crowdsim.observation import ObsConfig
    from eval.drivers import make_dqn_driver
    from train.dqn import make_train

    # The sub-cell grid alone: the trainer's state (its shapes, traced, nothing compiled) and
    # a controller whose meta is what a run of this config records.
    cfg = dataclasses.replace(RUN_CFG, obs_velocity=False)
    shapes = jax.eval_shape(make_train(cfg).init, jax.random.key(0))
    assert shapes.replay.storage.obs.grid.shape[-3:] == (5, 40, 30)
    assert shapes.obs.grid.shape[-3:] == (5, 40, 30)
    one_obs = jax.tree.map(lambda x: jnp.zeros(x.shape[1:], x.dtype), shapes.obs)
    save_controller(tmp_path / "c5.msgpack", "light", _random_light_params(one_obs),
                    {"n_actions": 4, "grid_shape": list(one_obs.grid.shape),
                     "config": cfg.to_dict()})
    ctrl = load_controller(tmp_path / "c5.msgpack")
    assert ctrl.meta["grid_shape"] == [5, 40, 30] and ctrl.grid_config == ObsConfig(subcell=True)
    assert make_dqn_driver(tmp_path / "c5.msgpack").obs_config == ObsConfig(subcell=True)
    shipped = load_controller()  # the town driver builds the grid the shipped one records
    assert make_dqn_driver().obs_config.shape == tuple(shipped.meta["grid_shape"])
    with pytest.raises(ValueError, match="grid_shape"):
        _ = Controller("light", ctrl.params, {"grid_shape": [4, 40, 30]}).grid_config
    # With the velocity layers too, trained and exported by RUN_CFG's run: 7 layers, read from
    # the training config.
    _, _, out_dir = full_run
    ctrl7 = load_controller(out_dir / "controller.msgpack")
    want = ObsConfig(subcell=True, velocity=True)
    assert ctrl7.meta["grid_shape"] == [7, 40, 30] and ctrl7.grid_config == want
    assert make_dqn_driver(out_dir).obs_config == want
    with pytest.raises(ValueError, match="grid_shape .*obs_velocity=True"):
        _ = Controller("light", ctrl7.params, {
            "grid_shape": [5, 40, 30],
            "config": {"obs_velocity": True, "obs_subcell": True}}).grid_config


def test_table_v_figures_and_intervals_by_hand():
    """10 episodes: 9 collision-free, 7 successes, 2 time-outs. The figures are those
    fractions, each with the Wilson 95% interval computed here from its formula, and the
    table prints them."""
    from crowdsim.evaluate import EvalResult

    n = 10
    collision = np.zeros(n, bool)
    collision[0] = True
    success = np.zeros(n, bool)
    success[3:] = True
    timeout = np.zeros(n, bool)
    timeout[1:3] = True
    f32 = np.ones(n, np.float32)
    res = EvalResult(collision=collision, goal=success.copy(), success=success, timeout=timeout,
                     speeding=np.zeros(n, bool), crossing_time_s=20 * f32, mean_speed=3 * f32,
                     min_distance_m=f32, mean_closest_distance_m=5 * f32,
                     episode_return=f32, episode_length=np.full(n, 300))
    fig = ev.figures(res)
    z = 1.959963984540054
    for rate, k in (("collision_free", 9), ("success", 7), ("timeout", 2)):
        p = k / n
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
        assert fig[rate] == pytest.approx(p)
        assert fig[f"{rate}_low"] == pytest.approx(centre - half, abs=1e-9)
        assert fig[f"{rate}_high"] == pytest.approx(centre + half, abs=1e-9)
    assert fig["crossing_time_s"] == pytest.approx(20.0) and fig["episodes"] == n
    text = ev.table({"intersection-3way": {"dqn": fig}})
    assert f"90.0% ({100 * fig['collision_free_low']:.1f}-" in text
