"""Multi-step targets (``TrainConfig.n_step``): the window read from the replay's ring against
a hand-computed case and a plain-Python walk, and the config's checks."""

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from train.config import TrainConfig
from train.dqn import Transition, n_step_window


def _storage(iteration, reward, terminated, truncated):
    n = len(reward)
    return Transition(obs=jnp.zeros(n), action=jnp.zeros(n, jnp.int32),
                      reward=jnp.asarray(reward, jnp.float32), next_obs=jnp.zeros(n),
                      terminated=jnp.asarray(terminated, bool), collided=jnp.zeros(n, bool),
                      truncated=jnp.asarray(truncated, bool),
                      iteration=jnp.asarray(iteration, jnp.int32))


def test_the_window_stops_at_an_episode_end_and_at_a_slot_not_yet_written():
    # 2 envs, 8 slots: slots 2t and 2t + 1 hold iteration t (t = 0..3); slot 3 (env 1 at
    # iteration 1) ends its episode (terminated), slot 4 (env 0 at iteration 2) is cut at
    # the time limit (truncated); rewards 1..8
    storage = _storage(iteration=[0, 0, 1, 1, 2, 2, 3, 3], reward=np.arange(1, 9),
                       terminated=[0, 0, 0, 1, 0, 0, 0, 0], truncated=[0, 0, 0, 0, 1, 0, 0, 0])
    reward, discount, last = n_step_window(storage, jnp.array([0, 1, 6, 4, 2]), n_step=3,
                                           n_envs=2, gamma=0.5)
    # slot 0: slots 0, 2, 4, all used (the cut at 4 ends the window after it): 1 + 3/2 + 5/4
    # slot 1: slots 1, 3 (terminated), not 5: 2 + 4/2
    # slot 6: the next slot of env 0 (0) holds iteration 0, not 4: one step
    # slot 4: truncated itself: one step
    # slot 2: slots 2, 4 (truncated), not 6: 3 + 5/2
    np.testing.assert_allclose(np.asarray(reward), [3.75, 4.0, 7.0, 5.0, 5.5])
    np.testing.assert_allclose(np.asarray(discount), [0.125, 0.25, 0.5, 0.5, 0.25])
    np.testing.assert_array_equal(np.asarray(last), [4, 3, 6, 4, 4])


def _walk(iteration, reward, ended, index, n_step, n_envs, gamma):
    """The window by hand: step forward one env's slots until n steps, an end or a gap."""
    total, slot, m = 0.0, index, 0
    while True:
        total += gamma**m * reward[slot]
        m += 1
        nxt = (slot + n_envs) % len(reward)
        if m == n_step or ended[slot] or iteration[nxt] != iteration[index] + m:
            return total, gamma**m, slot
        slot = nxt


@settings(max_examples=15, deadline=None)
@given(st.integers(1, 3), st.integers(1, 5), st.integers(1, 4),
       st.sampled_from([0.0, 0.5, 0.9, 0.99, 1.0]),
       st.integers(0, 2**31 - 1))
def test_the_window_equals_a_walk_along_each_envs_slots(n_envs, laps, n_step, gamma, seed):
    rng = np.random.default_rng(seed)
    capacity = n_envs * (laps + 1)
    written = rng.integers(1, 3 * capacity)  # iterations x n_envs slots written, ring wraps
    iteration = np.zeros(capacity, np.int64)
    for t in range(-(-written // n_envs)):
        for e in range(n_envs):
            if t * n_envs + e < written:
                iteration[(t * n_envs + e) % capacity] = t
    reward = rng.normal(size=capacity).astype(np.float32)
    terminated, truncated = rng.random(capacity) < 0.2, rng.random(capacity) < 0.1
    ended = terminated | truncated
    storage = _storage(iteration, reward, terminated, truncated)
    indices = np.arange(capacity)
    got = n_step_window(storage, jnp.asarray(indices), n_step, n_envs, gamma)
    want = [_walk(iteration, reward.astype(np.float64), ended, i, n_step, n_envs, gamma)
            for i in indices]
    np.testing.assert_allclose(np.asarray(got[0]), [w[0] for w in want], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(got[1]), [w[1] for w in want], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(got[2]), [w[2] for w in want])


def test_bad_n_step_settings_are_one_error_naming_the_field():
    with pytest.raises(ValueError, match="n_step: must be a positive integer"):
        TrainConfig(n_step=0)
    with pytest.raises(ValueError, match="buffer_size: must be a multiple of num_envs"):
        TrainConfig(n_step=3, num_envs=8, buffer_size=50_001, learning_starts=750)
    with pytest.raises(ValueError, match="n_step: must be 1 with the safety critic"):
        TrainConfig(n_step=3, network="small_safe")


def test_the_trainer_stores_adjacency_and_learns_the_toy_task_with_three_step_targets():
    import jax

    from tests.train.test_dqn import TINY
    from tests.train.toy_env import MatchEnv
    from train.dqn import make_train

    cfg = TrainConfig(**{**TINY, "n_step": 3})
    tr = make_train(cfg, MatchEnv())
    run_chunk = jax.jit(tr.run_chunk)
    state = jax.jit(tr.init)(jax.random.key(0))
    ms = []
    for _ in range(cfg.num_chunks):
        state, m = run_chunk(state)
        ms.append(jax.device_get(m))
    s = jax.device_get(state.replay.storage)
    # slot j holds the transition of env j % num_envs at an iteration of slot j // num_envs
    # modulo the capacity: the last write of each slot
    done_iters = int(state.iteration)
    per_lap = cfg.buffer_size // cfg.num_envs
    slot_iter = np.arange(cfg.buffer_size) // cfg.num_envs
    laps = (done_iters - 1 - slot_iter) // per_lap
    np.testing.assert_array_equal(s.iteration, slot_iter + laps * per_lap)
    # in the toy env truncation comes exactly at the horizon, never with a termination
    assert s.truncated.any() and not (s.truncated & s.terminated).any()
    last = jax.tree.map(lambda *x: np.sum(x), *ms[-4:])
    assert np.isfinite(float(last.loss_sum))
    # random play returns about 1/3 per episode, the optimum is 8 (epsilon 0.05: about 5.6)
    assert float(last.return_sum) / max(int(last.episodes), 1) > 3.0


def test_the_one_step_replay_stores_no_window_fields():
    import jax

    from tests.train.test_dqn import TINY
    from tests.train.toy_env import MatchEnv
    from train.dqn import make_train

    storage = jax.eval_shape(make_train(TrainConfig(**TINY), MatchEnv()).init,
                             jax.random.key(0)).replay.storage
    assert storage.truncated is None and storage.iteration is None
    three = jax.eval_shape(make_train(TrainConfig(**{**TINY, "n_step": 3}), MatchEnv()).init,
                           jax.random.key(0)).replay.storage
    assert three.truncated.shape == (TINY["buffer_size"],)
    assert three.iteration.dtype == np.int32
