"""The safety critic: its target on hand-made transitions, the constrained greedy rule (with
threshold 1 the plain argmax), the controller and the trainer that use them."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from train.config import TrainConfig
from train.safety import constrained_greedy, critic_loss, critic_targets, decide, split_outputs

ROOT = Path(__file__).resolve().parents[2]


def test_critic_target_hand_made_transitions():
    p_next = jnp.array([[0.1, 0.4, 0.8, 0.2]] * 4)
    a_next = jnp.array([1, 2, 0, 3])
    # 0: collided (terminal): 1. 1: goal (terminal, no collision): 0. 2: running: 0.9 x 0.8?
    # no: the online rule's action there is a_next[2] = 0, so 0.9 x 0.1. 3: truncated (not
    # terminated): bootstraps, 0.9 x 0.2.
    collided = jnp.array([True, False, False, False])
    terminated = jnp.array([True, True, False, False])
    got = np.asarray(critic_targets(p_next, a_next, collided, terminated, 0.9))
    np.testing.assert_allclose(got, [1.0, 0.0, 0.09, 0.18], rtol=1e-6)


def test_critic_loss_is_the_weighted_cross_entropy():
    logits = jnp.array([0.0, 2.0, -1.0])
    targets = jnp.array([1.0, 0.0, 0.25])
    weights = jnp.array([1.0, 0.5, 2.0])
    loss, err = critic_loss(logits, targets, weights)
    p = 1.0 / (1.0 + np.exp(-np.array([0.0, 2.0, -1.0])))
    bce = -(np.array([1.0, 0.0, 0.25]) * np.log(p) + np.array([0.0, 1.0, 0.75]) * np.log(1 - p))
    np.testing.assert_allclose(float(loss), np.mean(np.array([1.0, 0.5, 2.0]) * bce), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(err), p - np.array([1.0, 0.0, 0.25]), rtol=1e-5)


def test_constrained_greedy_hand_cases():
    q = jnp.array([[1.0, 4.0, 3.0, 2.0]] * 3)
    p = jnp.array([[0.05, 0.5, 0.1, 0.9],    # the best Q (a=1) is too risky: a=2
                   [0.05, 0.01, 0.1, 0.2],   # the best Q is allowed: a=1
                   [0.6, 0.7, 0.5, 0.9]])    # none allowed: the safest, a=2
    np.testing.assert_array_equal(np.asarray(constrained_greedy(q, p, 0.2)), [2, 1, 2])
    # at the threshold itself an action is allowed ("at most")
    np.testing.assert_array_equal(np.asarray(constrained_greedy(q, p, 0.5)), [1, 1, 2])
    np.testing.assert_array_equal(np.asarray(constrained_greedy(q, None, 0.2)), [1, 1, 1])


@settings(max_examples=60, deadline=None)
@given(q=arrays(np.float32, (5, 4),
                elements=st.floats(-50, 50, width=32, allow_subnormal=False)),
       logits=arrays(np.float32, (5, 4), elements=st.floats(-30, 30, width=32)))
def test_threshold_one_is_the_plain_argmax(q, logits):
    """Every probability is at most 1, even a logit whose sigmoid rounds to 1.0. (No
    subnormal Q-values: XLA on the CPU flushes them to zero, NumPy does not.)"""
    out = jnp.concatenate([jnp.asarray(q), jnp.asarray(logits)], axis=-1)
    np.testing.assert_array_equal(np.asarray(decide(out, 4, 1.0)), np.argmax(q, axis=-1))


def test_split_outputs_names_a_bad_width():
    q, p = split_outputs(jnp.zeros((2, 4)), 4)
    assert p is None and q.shape == (2, 4)
    q, p = split_outputs(jnp.zeros((2, 8)), 4)
    np.testing.assert_allclose(np.asarray(p), 0.5)
    with pytest.raises(ValueError, match="outputs"):
        split_outputs(jnp.zeros((2, 6)), 4)


@pytest.mark.parametrize("field,value", [("critic_gamma", 1.0), ("critic_threshold", 0.0),
                                         ("critic_threshold", 1.5)])
def test_bad_critic_fields_are_named(field, value):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**{field: value})


def test_a_critic_network_starts_from_a_small_controller():
    """The stage-3 "small" controller fills the patch layer and the task head of every seed's
    "small_safe" network; the critic keeps its own fresh weights, which allow every action
    (probabilities about 0.01), so the start drives as the controller it grew from."""
    from train.controller import load_controller
    from train.dqn import greedy_actions, make_train
    from train.run import start_from_controller

    init = str(ROOT / "train" / "data" / "stage3_controller.msgpack")
    cfg = TrainConfig(num_envs=2, chunk_steps=16, total_steps=16, buffer_size=32,
                      learning_starts=8, num_seeds=2, checkpoint_every_chunks=0,
                      network="small_safe", init_controller=init)
    tr = make_train(cfg)
    fresh = jax.jit(jax.vmap(tr.init))(jax.random.split(jax.random.key(0), 2))
    state = start_from_controller(fresh, cfg)
    small = load_controller(init)
    for got in (state.learner.params, state.learner.target_params):
        for seed in range(2):
            for name, want in small.params["params"].items():
                jax.tree.map(lambda a, b, s=seed: np.testing.assert_array_equal(a[s], b),
                             got["params"][name], want)
            jax.tree.map(lambda a, b, s=seed: np.testing.assert_array_equal(a[s], b[s]),
                         got["params"]["critic"], fresh.learner.params["params"]["critic"])
    obs = jax.tree.map(lambda x: x[0], tr.to_grid(state.obs))
    params0 = jax.tree.map(lambda x: x[0], state.learner.params)
    out = tr.network.apply(params0, obs)
    assert float(jnp.max(jax.nn.sigmoid(out[:, 4:]))) < 0.05
    np.testing.assert_array_equal(np.asarray(greedy_actions(tr.network, params0, obs, 0.2)),
                                  np.asarray(small.act(obs)))
    with pytest.raises(ValueError, match="init_controller"):
        start_from_controller(fresh, TrainConfig(network="light", init_controller=init))


def test_critic_training_stores_each_collision_and_trains_the_critic():
    """A tiny run of random driving at the 3-way intersection: the replay holds as many
    collision flags as the chunks counted collisions, only on terminal steps; the losses are
    finite, and the critic's parameters moved."""
    from train.dqn import make_train

    cfg = TrainConfig(num_envs=4, total_steps=256, chunk_steps=128, buffer_size=256,
                      learning_starts=32, batch_size=8, num_seeds=1, target_update_every=10,
                      network="small_safe", replay_obs="compact", eps_start=1.0,
                      guide_prob=0.0, reward="safe")
    tr = make_train(cfg)
    chunk = jax.jit(tr.run_chunk)
    state = jax.jit(tr.init)(jax.random.key(3))
    critic0 = state.learner.params["params"]["critic"]
    counted = 0
    for _ in range(2):
        state, m = chunk(state)
        assert np.isfinite(float(m.loss_sum))
        counted += int(m.collisions)
    items = jax.device_get(state.replay.storage)
    assert int(state.replay.size) == 256  # every transition of the run, none overwritten
    assert int(np.sum(items.collided)) == counted
    assert not np.any(items.collided & ~items.terminated)
    moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))),
                         state.learner.params["params"]["critic"], critic0)
    assert max(jax.tree.leaves(moved)) > 0


def test_a_controller_drives_by_its_critic_threshold(tmp_path):
    """A saved "small_safe" controller acts by its config's threshold unless its JSON sets its
    own; its evaluation policy carries the same threshold."""
    from crowdsim.observation import Observation
    from train.controller import load_controller, save_controller
    from train.networks import make_network

    net = make_network("small_safe")
    obs = Observation(grid=jax.random.uniform(jax.random.key(0), (64, 7, 40, 30)),
                      speed=jnp.linspace(0.0, 10.0, 64))
    params = net.init(jax.random.key(1), jax.tree.map(lambda x: x[0], obs))
    # critic logits spread over (0, 1) so that the threshold matters
    params["params"]["critic"]["Dense_1"]["bias"] = jnp.array([-3.0, -1.0, 0.0, 1.0])
    out = net.apply(params, obs)
    meta = {"n_actions": 4, "grid_shape": [7, 40, 30],
            "config": {"critic_threshold": 0.3, "obs_subcell": True, "obs_velocity": True}}
    save_controller(tmp_path / "c.msgpack", "small_safe", params, meta)
    ctrl = load_controller(tmp_path / "c.msgpack")
    assert ctrl.critic_threshold == 0.3
    want = np.asarray(decide(out, 4, 0.3))
    np.testing.assert_array_equal(np.asarray(ctrl.act(obs)), want)
    assert not np.array_equal(want, np.asarray(decide(out, 4, 1.0)))
    np.testing.assert_array_equal(np.asarray(ctrl.q_values(obs)), np.asarray(out[:, :4]))
    policy = ctrl.policy()
    got = jax.vmap(lambda o: policy(None, o, None, None))(obs)
    np.testing.assert_array_equal(np.asarray(got), want)
    save_controller(tmp_path / "d.msgpack", "small_safe", params, {**meta, "critic_threshold": 1.0})
    np.testing.assert_array_equal(np.asarray(load_controller(tmp_path / "d.msgpack").act(obs)),
                                  np.asarray(decide(out, 4, 1.0)))
