"""The constrained objective: the collision multiplier's dual ascent, the price it adds to the
learner's targets, and a killed-and-resumed constrained run."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.train.toy_env import MatchEnv
from train.config import TrainConfig
from train.dqn import Transition, dual_ascent_step, make_train, n_step_window, priced_reward
from train.run import run

# The toy env's wrong action ends the episode as a "collision".
TINY = dict(num_envs=4, total_steps=600, chunk_steps=200, network="light", buffer_size=256,
            learning_starts=64, batch_size=16, target_update_every=20, eps_decay_steps=300,
            optimizer="adam", learning_rate=1e-3, gamma=0.9, reward="env",
            action_repeat=1, guide_prob=0.0)
CONSTRAINED = dict(TINY, collision_rate_target=0.05, lagrange_lr=2.0, lagrange_max=3.0)


def _step(multiplier, collisions, episodes, **fields):
    cfg = TrainConfig(**{**TINY, "collision_rate_target": 0.02, "lagrange_lr": 10.0,
                         "lagrange_max": 5.0, **fields})
    out = dual_ascent_step(jnp.float32(multiplier), jnp.int32(collisions), jnp.int32(episodes),
                           cfg)
    return float(out)


def test_dual_ascent_step_hand_computed():
    # 3 of 50 episodes: rate 0.06, 0.04 above the target, times lr 10 -> +0.4
    assert _step(1.0, 3, 50) == pytest.approx(1.4, abs=1e-6)
    assert _step(1.0, 0, 50) == pytest.approx(0.8, abs=1e-6)  # none: -0.2
    assert _step(0.1, 0, 50) == 0.0  # projected onto >= 0
    assert _step(4.9, 50, 50) == 5.0  # capped at lagrange_max
    assert _step(1.0, 0, 0) == 1.0  # no episode ended: no information, no step
    assert _step(1.0, 3, 50, collision_rate_target=0.0) == 1.0  # unconstrained: fixed


def test_priced_reward_charges_only_collisions():
    reward = jnp.array([1.0, -40.0, 0.5], jnp.float32)
    collided = jnp.array([False, True, False])
    np.testing.assert_array_equal(np.asarray(priced_reward(reward, collided, 2.5)),
                                  [1.0, -42.5, 0.5])


@pytest.mark.parametrize("field, value", [("collision_rate_target", 1.0),
                                          ("collision_rate_target", -0.01),
                                          ("lagrange_lr", -1.0),
                                          ("lagrange_max", float("nan"))])
def test_bad_constraint_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**{**TINY, field: value})


def test_the_window_charges_the_price_on_each_collision_it_sums():
    """n_step_window with a price equals the window over rewards repriced beforehand."""
    # one env (n_envs 1), one episode of 3 steps ending in a collision, then a fresh one
    reward = jnp.array([1.0, 1.0, -10.0, 1.0], jnp.float32)
    terminated = jnp.array([False, False, True, False])
    storage = Transition(obs=jnp.zeros(4), action=jnp.zeros(4, jnp.int32), reward=reward,
                         next_obs=jnp.zeros(4), terminated=terminated, collided=terminated,
                         truncated=jnp.zeros(4, bool), iteration=jnp.arange(4, dtype=jnp.int32))
    idx = jnp.array([0, 1, 3], jnp.int32)
    got, disc, last = n_step_window(storage, idx, 3, 1, 0.5, collision_price=4.0)
    # from slot 0: 1 + 0.5 * 1 + 0.25 * (-10 - 4); from 1: 1 + 0.5 * (-14); from 3: 1
    np.testing.assert_allclose(np.asarray(got), [1.5 - 3.5, 1.0 - 7.0, 1.0], rtol=1e-6)
    repriced = storage.replace(reward=priced_reward(reward, terminated, 4.0))
    want, disc0, last0 = n_step_window(repriced, idx, 3, 1, 0.5)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    np.testing.assert_array_equal(np.asarray(last), np.asarray(last0))


@pytest.fixture(scope="module")
def trained():
    """(trainer, state after one chunk of the constrained toy run)."""
    tr = make_train(TrainConfig(**CONSTRAINED), MatchEnv())
    state, metrics = jax.jit(tr.run_chunk)(jax.jit(tr.init)(jax.random.key(0)))
    return tr, state, metrics


def test_an_update_with_a_price_is_the_update_on_repriced_rewards(trained):
    tr, state, _ = trained
    rs = state.replay
    assert bool(jnp.any(rs.storage.collided[: int(rs.size)]))  # the toy collides often
    upd = jax.jit(tr.update)
    key, beta, price = jax.random.key(3), jnp.float32(0.7), jnp.float32(6.0)
    priced, _, _ = upd(state.learner, rs, key, beta, price)
    storage = rs.storage.replace(reward=priced_reward(rs.storage.reward, rs.storage.collided,
                                                      price))
    repriced, _, _ = upd(state.learner, rs.replace(storage=storage), key, beta, jnp.float32(0))
    chex.assert_trees_all_close(priced.params, repriced.params, rtol=1e-6, atol=1e-7)
    free, _, _ = upd(state.learner, rs, key, beta, jnp.float32(0))
    differs = jax.tree.map(lambda a, b: not np.allclose(a, b), free.params, priced.params)
    assert any(jax.tree.leaves(differs))  # the price reached the gradient


def test_the_trainer_steps_the_multiplier_by_each_chunks_collision_rate(trained):
    tr, state, m1 = trained
    rate = int(m1.collisions) / int(m1.episodes)
    assert int(m1.episodes) > 0
    want = np.clip(2.0 * (rate - 0.05), 0.0, 3.0)
    assert float(m1.collision_multiplier) == pytest.approx(want, abs=1e-6)
    assert float(state.collision_multiplier) == float(m1.collision_multiplier)
    _, m2 = jax.jit(tr.run_chunk)(state)
    rate2 = int(m2.collisions) / int(m2.episodes)
    want2 = np.clip(want + 2.0 * (rate2 - 0.05), 0.0, 3.0)
    assert float(m2.collision_multiplier) == pytest.approx(want2, abs=1e-5)


def test_a_killed_and_resumed_constrained_run_ends_like_an_uninterrupted_one(tmp_path):
    cfg = TrainConfig(**{**CONSTRAINED, "num_seeds": 2, "checkpoint_every_chunks": 1})
    env = MatchEnv()
    full, rec_full = run(cfg, tmp_path / "full", env=env, make_figure=False)
    run(cfg, tmp_path / "cut", env=env, max_chunks=2, make_figure=False)
    resumed, rec_res = run(cfg, tmp_path / "cut", env=env, resume=True)
    assert float(np.max(np.asarray(full.collision_multiplier))) > 0
    chex.assert_trees_all_equal(full.collision_multiplier, resumed.collision_multiplier)
    chex.assert_trees_all_equal(full.learner.params, resumed.learner.params)
    assert rec_res == rec_full
    assert [r["collision_multiplier"] for r in rec_full][-2:] == list(
        np.asarray(full.collision_multiplier, np.float64))
    # the learning curve shows the multiplier's panel
    assert (tmp_path / "cut" / "learning_curve.png").stat().st_size > 1000
