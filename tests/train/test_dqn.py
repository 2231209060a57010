"""Double DQN: hand-computed targets, loss weights, single trace, and end-to-end learning."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tests.train.toy_env import MatchEnv
from train.config import TrainConfig
from train.dqn import (
    double_dqn_targets,
    linear_schedule,
    make_train,
    td_loss,
)

TINY = dict(num_envs=4, total_steps=4000, chunk_steps=200, network="light", buffer_size=1000,
            learning_starts=100, batch_size=32, target_update_every=100, eps_decay_steps=2000,
            optimizer="adam", learning_rate=1e-3, gamma=0.9, reward="env",
            action_repeat=1, guide_prob=0.0)


@pytest.fixture(scope="module")
def tiny():
    """(trainer, jitted run_chunk, state after one chunk) shared by the tests (one compile)."""
    tr = make_train(TrainConfig(**TINY), MatchEnv())
    run_chunk = jax.jit(tr.run_chunk)
    state, _ = run_chunk(jax.jit(tr.init)(jax.random.key(0)))
    return tr, run_chunk, state


def test_double_dqn_target_hand_computed():
    q_online = jnp.array([[1.0, 5.0, 2.0], [0.0, 0.0, 3.0], [4.0, 1.0, 0.0]])
    q_target = jnp.array([[10.0, 7.0, 20.0], [1.0, 2.0, 6.0], [8.0, 9.0, 30.0]])
    reward = jnp.array([1.0, -1.0, 0.5])
    terminated = jnp.array([False, True, False])
    gamma = 0.5
    got = np.asarray(double_dqn_targets(q_online, q_target, reward, terminated, gamma))
    # Row 0: online picks a=1, target says 7 -> 1 + 0.5 * 7 (not the target's max 20).
    # Row 1: terminated -> reward only. Row 2: online picks a=0, target 8 -> 0.5 + 4.
    np.testing.assert_allclose(got, [4.5, -1.0, 4.5])
    dqn = np.asarray(double_dqn_targets(q_online, q_target, reward, terminated, gamma, False))
    np.testing.assert_allclose(dqn, [11.0, -1.0, 15.5])


def test_truncation_bootstraps_termination_does_not():
    q = jnp.array([[2.0, 3.0]] * 2)
    # The same transition, once terminated and once only truncated (terminated False).
    got = np.asarray(double_dqn_targets(q, q, jnp.array([1.0, 1.0]), jnp.array([True, False]),
                                        0.9))
    np.testing.assert_allclose(got, [1.0, 1.0 + 0.9 * 3.0])


def test_td_loss_weights_and_huber():
    q = jnp.array([0.0, 0.0, 0.0])
    targets = jnp.array([0.5, 3.0, -2.0])
    w = jnp.array([1.0, 0.5, 0.25])
    loss, td = td_loss(q, targets, w, "huber")
    # Huber(delta=1): 0.5 d^2 for |d| <= 1 else |d| - 0.5.
    expect = (1.0 * 0.125 + 0.5 * 2.5 + 0.25 * 1.5) / 3
    np.testing.assert_allclose(float(loss), expect, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(td), [-0.5, -3.0, 2.0])
    loss_mse, _ = td_loss(q, targets, w, "mse")
    np.testing.assert_allclose(float(loss_mse), (0.125 + 0.5 * 4.5 + 0.25 * 2.0) / 3, rtol=1e-6)
    # The target is a constant: no gradient flows into it.
    g = jax.grad(lambda t: td_loss(q, t, w)[0])(targets)
    np.testing.assert_array_equal(np.asarray(g), 0.0)


def test_linear_schedule():
    vals = [float(linear_schedule(1.0, 0.05, 100, t)) for t in (0, 50, 100, 1000)]
    np.testing.assert_allclose(vals, [1.0, 0.525, 0.05, 0.05], rtol=1e-6)


def test_update_is_traced_once(tiny):
    tr, _, state = tiny

    @jax.jit
    @chex.assert_max_traces(n=1)
    def upd(learner, replay, key, beta):
        return tr.update(learner, replay, key, beta)

    learner, replay = state.learner, state.replay
    before = jax.tree.map(np.asarray, learner.params)
    for i in range(3):
        learner, replay, (loss, _) = upd(learner, replay, jax.random.key(i), jnp.float32(0.5))
    assert int(learner.updates) == int(state.learner.updates) + 3
    assert np.isfinite(float(loss))
    changed = jax.tree.map(lambda a, b: not np.array_equal(a, np.asarray(b)), before,
                           learner.params)
    assert any(jax.tree.leaves(changed))


def test_hard_target_sync_every_n_updates(tiny):
    _, _, state = tiny
    tr = make_train(TrainConfig(**{**TINY, "target_update_every": 3}), MatchEnv())
    upd = jax.jit(tr.update)
    learner, replay = state.learner, state.replay
    # Advance to just after a sync, then check the target is frozen for 2 updates and synced on
    # the 3rd.
    while int(learner.updates) % 3 != 0:
        learner, replay, _ = upd(learner, replay, jax.random.key(9), 0.5)
    frozen = learner.target_params
    for i in range(3):
        learner, replay, _ = upd(learner, replay, jax.random.key(10 + i), 0.5)
        same_as_frozen = jax.tree.all(
            jax.tree.map(lambda a, b: np.array_equal(a, b), frozen, learner.target_params)
        )
        same_as_online = jax.tree.all(
            jax.tree.map(lambda a, b: np.array_equal(a, b), learner.params, learner.target_params)
        )
        if i < 2:
            assert same_as_frozen and not same_as_online
        else:
            assert same_as_online


def test_polyak_target_moves_tau_of_the_way_at_every_update(tiny):
    """target_tau > 0: after each update, target = old target + tau (new online - old target),
    computed here in NumPy from the two networks the trainer hands back."""
    _, _, state = tiny
    tau = 0.25
    tr = make_train(TrainConfig(**{**TINY, "target_tau": tau}), MatchEnv())
    upd = jax.jit(tr.update)
    learner, replay = state.learner, state.replay
    for i in range(3):
        old_target = jax.device_get(learner.target_params)
        learner, replay, _ = upd(learner, replay, jax.random.key(20 + i), 0.5)
        expected = jax.tree.map(lambda t, p: t + np.float32(tau) * (np.asarray(p) - t),
                                old_target, jax.device_get(learner.params))
        chex.assert_trees_all_close(jax.device_get(learner.target_params), expected,
                                    rtol=1e-6, atol=1e-7)
        moved = jax.tree.map(lambda a, b: not np.array_equal(a, np.asarray(b)), old_target,
                             learner.target_params)
        assert any(jax.tree.leaves(moved))


def test_stored_transitions_keep_termination_and_final_observation(tiny):
    _, _, state = tiny
    s = state.replay.storage
    n = int(state.replay.size)
    s = jax.device_get(s)  # NumPy from here (eager jax slicing compiles per slice)
    reward, term = s.reward[:n], s.terminated[:n]
    action = s.action[:n]
    target = np.argmax(np.asarray(s.obs.grid[:n, 0, 0, :], np.float32), axis=-1)
    # In the toy env a wrong action is exactly a termination, and it earns 0.
    np.testing.assert_array_equal(term, action != target)
    np.testing.assert_array_equal(reward, (action == target).astype(np.float32))
    # Every stored next observation shows one lit cell (the final observation, never garbage).
    np.testing.assert_array_equal(s.next_obs.grid[:n, 0].sum(axis=(1, 2)), 1.0)


def test_same_key_same_result_and_vmapped_train_shapes(tiny):
    tr, run_chunk, state = tiny
    a, _ = run_chunk(state)
    b, _ = run_chunk(state)
    chex.assert_trees_all_equal(a.learner.params, b.learner.params)
    assert int(a.learner.updates) > 0
    # The whole run as one scan, vmapped over seeds: traced only (compiling it here would cost
    # as much as the rest of the file; test_run trains two seeds through vmap for real).
    cfg = TrainConfig(**TINY)
    keys = jax.random.split(jax.random.key(4), 3)
    final, metrics = jax.eval_shape(jax.vmap(tr.train), keys)
    assert metrics.env_steps.shape == (3, cfg.num_chunks)
    assert final.replay.storage.obs.grid.shape == (3, cfg.buffer_size, 3, 4, 4)


def test_tiny_config_learns_the_toy_task(tiny):
    tr, run_chunk, state = tiny
    cfg = TrainConfig(**TINY)
    ms = []
    for _ in range(cfg.num_chunks - 1):  # the fixture ran the first chunk
        state, m = run_chunk(state)
        ms.append(jax.device_get(m))  # NumPy: summing jax arrays would slice them op by op
    first = jax.tree.map(lambda *x: np.sum(x), *ms[:4])
    last = jax.tree.map(lambda *x: np.sum(x), *ms[-4:])
    mean_return = [float(m.return_sum) / max(int(m.episodes), 1) for m in (first, last)]
    # Random play returns about 1/3 per episode; the optimum is 8 (epsilon 0.05: about 5.6).
    assert mean_return[0] < 1.0
    assert mean_return[-1] > 3.0, mean_return
    env = MatchEnv()
    obs, _ = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(5), 64))
    greedy = jax.jit(tr.act)(state.learner.params, obs, jax.random.key(0), 0.0)
    target = np.argmax(np.asarray(obs.grid[:, 0, 0, :]), axis=-1)
    assert np.mean(np.asarray(greedy) == target) > 0.95


@pytest.mark.parametrize("field, value", [("num_envs", 0), ("gamma", 1.5), ("network", "big"),
                                          ("chunk_steps", 201), ("double", "yes"),
                                          ("action_repeat", 0), ("reward", "other"),
                                          ("guide_prob", 1.5), ("guide_gap_m", float("nan")),
                                          ("collision_scale", float("inf")),
                                          ("obs_subcell", 1), ("prioritized", 0),
                                          ("target_tau", -0.1), ("target_tau", 1.5),
                                          ("teacher_weight", -1.0),
                                          ("teacher_margin", float("nan")),
                                          ("teacher_at_intersections", "sea"),
                                          ("teacher_in_town", "guide"),
                                          ("lookahead_clear_on_road_only", 1),
                                          ("lookahead_reaction_frames", -3),
                                          ("lookahead_reaction_frames", 1.5),
                                          ("teacher_faster_margin_scale", 0.5)])
def test_bad_config_names_field(field, value):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**{**TINY, field: value})


def test_a_teacher_of_the_town_alone_needs_town_episodes():
    with pytest.raises(ValueError, match="teacher_at_intersections"):
        TrainConfig(**{**TINY, "teacher_weight": 1.0, "teacher_at_intersections": "none"})
    TrainConfig(**{**TINY, "teacher_weight": 1.0})  # the guide labels the intersection


def test_greedy_actions_are_the_argmax_of_q():
    """Epsilon 0: the actions are NumPy's argmax of the network's Q-values."""
    obs, _ = jax.jit(jax.vmap(MatchEnv().reset))(jax.random.split(jax.random.key(0), 256))
    tr = make_train(TrainConfig(**TINY), MatchEnv())
    params = jax.jit(tr.network.init)(jax.random.key(1), jax.tree.map(lambda x: x[0], obs))
    q = np.asarray(jax.jit(tr.network.apply)(params, obs))
    a = np.asarray(jax.jit(tr.act)(params, obs, jax.random.key(2), 0.0))
    np.testing.assert_array_equal(a, np.argmax(q, axis=-1))


def test_progress_reward_needs_the_intersection_env():
    with pytest.raises(ValueError, match="env"):
        make_train(TrainConfig(**{**TINY, "reward": "progress"}), MatchEnv())


def test_value_rescale_hand_values_and_rescaled_target():
    from train.dqn import value_rescale

    np.testing.assert_allclose(np.asarray(value_rescale(jnp.array([0.0, 3.0, -8.0]))),
                               [0.0, 1.003, -2.008], rtol=1e-6)
    # Q_target(s', a*) = h(10) in the rescaled space; r = 1, gamma 0.5: h(1 + 0.5 x 10) = h(6)
    q = value_rescale(jnp.array([[10.0, 2.0]]))
    got = double_dqn_targets(q, q, jnp.array([1.0]), jnp.array([False]), 0.5, rescale=True)
    np.testing.assert_allclose(np.asarray(got), [np.sqrt(7.0) - 1.0 + 0.006], rtol=1e-5)
    # terminated: h(r) alone (a collision of -445 -> -20.56...)
    got = double_dqn_targets(q, q, jnp.array([-445.0]), jnp.array([True]), 0.5, rescale=True)
    np.testing.assert_allclose(np.asarray(got), [-(np.sqrt(446.0) - 1.0) - 0.445], rtol=1e-6)


@settings(max_examples=100, deadline=None)
@given(x=arrays(np.float32, 16, elements=st.floats(-1000, 1000, width=32,
                                                    allow_subnormal=False)))
def test_value_rescale_is_inverted_and_keeps_the_order(x):
    from train.dqn import value_rescale, value_unrescale

    y = np.asarray(value_rescale(jnp.asarray(x)))
    np.testing.assert_allclose(np.asarray(value_unrescale(jnp.asarray(y))), x,
                               rtol=1e-3, atol=1e-3)
    order = np.argsort(x, kind="stable")
    assert np.all(np.diff(y[order]) >= 0)  # monotone: the greedy argmax is unchanged
