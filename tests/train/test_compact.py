"""Compact replay observations (train.compact): the grid rebuilt from one is the env's, the
replay keeps one as added, and compact-mode training is grid-mode training with float16 grids."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import crowdsim
from crowdsim.observation import ObsConfig, footprint_mask, observe_cells
from train.compact import (
    CompactObservation,
    compact_env,
    compact_observation,
    grid_of,
    stored,
)
from train.config import TrainConfig
from train.dqn import Transition, make_train
from train.replay import PrioritizedReplay, item_bytes, max_capacity

OBS = ObsConfig(subcell=True, velocity=True)  # the shipped recipe's 7 layers
STEPS = 90  # env steps of the rollouts below (6 s: the car reaches the crossings)


def _rollout(obs_config: ObsConfig, n_envs: int = 6):
    """(env states [STEPS, n_envs] after each step of a car at full throttle, env, params) of
    the 3-way intersection."""
    env, params = crowdsim.make("intersection-3way", obs=obs_config)

    @jax.jit
    def run(key):
        _, st = jax.vmap(env.reset, (0, None))(jax.random.split(key, n_envs), params)

        def step(st, k):
            act = jnp.full(n_envs, 3, jnp.int32)
            _, st, *_ = jax.vmap(env.step, (0, 0, 0, None))(jax.random.split(k, n_envs), st,
                                                             act, params)
            return st, st

        return jax.lax.scan(step, st, jax.random.split(key, STEPS))[1]

    return jax.device_get(run(jax.random.key(3))), env, params


@pytest.fixture(scope="module")
def states7():
    return _rollout(OBS)


def _observations(env, params, states, k):
    """(env grids f32[N, L, H, W], compact observations [N], pedestrian cells i32[N, P]) of
    the flattened states."""
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), states)

    @jax.jit
    def both(st):
        grid = jax.vmap(env.get_obs, (0, None))(st, params)
        route = params.route if params.obs.path else None
        compact = jax.vmap(lambda c, p: compact_observation(c, p, params.obs, k, route))(
            st.car, st.peds)
        cells = jax.vmap(lambda c, p: observe_cells(c, p, params.obs, route)[0])(st.car, st.peds)
        return grid, compact, cells

    return jax.device_get(both(flat))


def _footprint(params):
    vp = params.sim.vehicle
    return footprint_mask(params.obs, vp.length_m, vp.width_m)


def _rebuilt(compact, params, dtype):
    fn = jax.jit(lambda c: grid_of(stored(c, dtype), params.obs, _footprint(params)))
    return jax.device_get(fn(compact))


def test_grid_of_equals_the_env_observation(states7):
    states, env, params = states7
    grid, compact, cells = _observations(env, params, states, k=64)
    n_cells = OBS.n_rows * OBS.n_cols
    writers = np.sum(cells < n_cells, axis=-1)
    assert writers.max() >= 10 and (writers > 0).sum() >= 50  # pedestrians are in the grids
    assert compact.cell.dtype == np.int16 and compact.values.dtype == np.float32
    assert compact.cell.shape[-1] == 50  # K = 64 capped at the 50 pedestrian slots
    assert (compact.overflow == 0).all()
    # float32 values: the env's grid exactly; float16: the env's grid cast by NumPy.
    g32 = _rebuilt(compact, params, jnp.float32)
    np.testing.assert_array_equal(g32.grid, grid.grid)
    np.testing.assert_array_equal(g32.speed, grid.speed)
    g16 = _rebuilt(compact, params, jnp.float16)
    assert g16.grid.dtype == np.float16
    np.testing.assert_array_equal(g16.grid, grid.grid.astype(np.float16))


def test_more_pedestrians_than_slots_overflow_and_keep_the_nearest(states7):
    states, env, params = states7
    k = 2
    grid, compact, cells = _observations(env, params, states, k=k)
    n_cells = OBS.n_rows * OBS.n_cols
    writers = np.sum(cells < n_cells, axis=-1)
    assert (writers > k).any()
    np.testing.assert_array_equal(compact.overflow, np.maximum(writers - k, 0))
    rebuilt = _rebuilt(compact, params, jnp.float32).grid.reshape(len(writers), OBS.n_layers, -1)
    env_grid = grid.grid.reshape(rebuilt.shape)
    background = env_grid[0] * 0
    background[0] = _footprint(params).reshape(-1)
    er, ec = OBS.ego_cell
    for i in np.nonzero(writers > k)[0]:
        kept = compact.cell[i][compact.cell[i] < n_cells].astype(int)
        assert len(kept) == k
        # the kept pedestrians' cells hold the env's values, every other cell the background
        np.testing.assert_array_equal(rebuilt[i][:, kept], env_grid[i][:, kept])
        rest = np.setdiff1d(np.arange(n_cells), kept)
        np.testing.assert_array_equal(rebuilt[i][:, rest], background[:, rest])
        # and they are the nearest to the ego's centre (cell centres, in half cells)
        dist = lambda c: (2 * (er - c // OBS.n_cols) - 1) ** 2 + (2 * (ec - c % OBS.n_cols) - 1) ** 2  # noqa: E731,E501
        dropped = np.setdiff1d(cells[i][cells[i] < n_cells], kept)
        assert dist(kept).max() <= dist(dropped).min()


def test_path_layer_is_rebuilt_too():
    obs = ObsConfig(subcell=True, velocity=True, path=True)
    states, env, params = _rollout(obs, n_envs=2)
    grid, compact, _ = _observations(env, params, states, k=64)
    assert compact.path_cell.dtype == np.int16
    np.testing.assert_array_equal(_rebuilt(compact, params, jnp.float32).grid, grid.grid)


def test_replay_keeps_a_compact_transition_as_added():
    rng = np.random.default_rng(0)
    n, k, lp = 5, 8, 7

    def obs():
        return CompactObservation(
            cell=rng.integers(0, 1201, (n, k)).astype(np.int16),
            values=rng.normal(size=(n, lp, k)).astype(np.float32),
            speed=rng.uniform(0, 10, n).astype(np.float32),
            overflow=rng.integers(0, 3, n).astype(np.int32))

    trans = Transition(obs=obs(), action=rng.integers(0, 4, n).astype(np.int32),
                       reward=rng.normal(size=n).astype(np.float32), next_obs=obs(),
                       terminated=rng.random(n) < 0.5, collided=rng.random(n) < 0.5)
    store = jax.tree.map(jnp.asarray, trans).replace(
        obs=stored(trans.obs, jnp.float16), next_obs=stored(trans.next_obs, jnp.float16))
    buf = PrioritizedReplay(capacity=8)
    one = jax.tree.map(lambda x: x[0], store)
    state = jax.device_get(jax.jit(lambda s: buf.add(buf.init(one), s))(store))
    slots = np.arange(n)  # an empty buffer fills slots 0..n-1 in order
    for got, want in zip(jax.tree.leaves(state.storage), jax.tree.leaves(trans)):
        want = want.astype(np.float16) if want.dtype == np.float32 and want.ndim == 3 else want
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got[slots], want)


def test_bytes_per_transition_and_capacity_in_2_gib():
    def obs(k, dtype, lead=()):
        return CompactObservation(cell=np.zeros(lead + (k,), np.int16),
                                  values=np.zeros(lead + (7, k), dtype),
                                  speed=np.zeros(lead, np.float32),
                                  overflow=np.zeros(lead, np.int32))

    def trans(o):
        return Transition(obs=o, action=np.int32(0), reward=np.float32(0), next_obs=o,
                          terminated=np.bool_(False), collided=np.bool_(False))

    # by hand: 2 x (64 cells x 2 B + 7 x 64 values x 2 B + speed 4 + overflow 4) + action 4
    # + reward 4 + terminated 1 + collided 1
    assert item_bytes(trans(obs(64, np.float16))) == 2 * (128 + 896 + 8) + 10 == 2074
    assert max_capacity(2074, 2**31) >= 1_000_000
    grid = crowdsim.Observation(grid=np.zeros((7, 40, 30), np.float16), speed=np.float32(0))
    assert item_bytes(trans(grid)) == 2 * (16800 + 4) + 10
    assert max_capacity(2 * 16804 + 10, 2**31) < 70_000


# A short run of the shipped recipe's env, network and decision interval, tiny sizes: no
# overflow is possible (K = 64 >= the 50 pedestrian slots of the 3-way intersection).
TINY = dict(num_envs=2, total_steps=64, chunk_steps=32, buffer_size=64, learning_starts=16,
            batch_size=8, num_seeds=1, target_update_every=10, obs_dtype="float16")


@pytest.fixture(scope="module")
def two_modes():
    """{mode: (trainer, [state after each of 2 chunks], [metrics])} of TINY."""
    out = {}
    for mode in ("grid", "compact"):
        tr = make_train(TrainConfig(**TINY, replay_obs=mode))
        chunk = jax.jit(tr.run_chunk)
        state = jax.jit(tr.init)(jax.random.key(0))
        states, metrics = [], []
        for _ in range(2):
            state, m = chunk(state)
            states.append(jax.device_get(state))
            metrics.append(jax.device_get(m))
        out[mode] = (tr, states, metrics)
    return out


def test_compact_training_runs_with_finite_losses(two_modes):
    tr, states, metrics = two_modes["compact"]
    store = states[-1].replay.storage
    assert isinstance(store.obs, CompactObservation)
    assert store.obs.cell.shape == (64, 50) and store.obs.cell.dtype == np.int16
    assert store.obs.values.shape == (64, 7, 50) and store.obs.values.dtype == np.float16
    assert isinstance(states[-1].obs, CompactObservation)
    assert sum(int(m.n_updates) for m in metrics) > 0
    assert all(np.isfinite(m.loss_sum) and int(m.overflowed) == 0 for m in metrics)
    # the exported controller's grid (train.run._export)
    obs0 = jax.tree.map(lambda x: x[0], states[-1].obs)
    assert jax.eval_shape(tr.to_grid, obs0).grid.shape == (7, 40, 30)


def test_compact_training_equals_grid_training_with_float16_grids(two_modes):
    """Same env steps, actions (acting on the same float32 grid), stored grids, samples,
    losses and parameters, bit for bit."""
    _, g_states, g_metrics = two_modes["grid"]
    tr, c_states, c_metrics = two_modes["compact"]
    for gm, cm in zip(g_metrics, c_metrics):
        for name in ("loss_sum", "q_sum", "n_updates", "episodes", "return_sum"):
            np.testing.assert_array_equal(getattr(cm, name), getattr(gm, name), err_msg=name)
    g, c = g_states[-1], c_states[-1]
    writes = c.replay.storage.next_obs.cell < OBS.n_rows * OBS.n_cols
    assert writes.any(axis=-1).sum() >= 5, "too few stored grids with pedestrians"
    np.testing.assert_array_equal(c.replay.storage.action, g.replay.storage.action)
    rebuilt = jax.device_get(jax.jit(tr.to_grid)(c.replay.storage.next_obs))
    np.testing.assert_array_equal(rebuilt.grid, g.replay.storage.next_obs.grid)
    for a, b in zip(jax.tree.leaves(c.learner), jax.tree.leaves(g.learner)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(c.replay.nodes, g.replay.nodes)


def test_compact_env_leaves_the_original_alone():
    from train.dqn import make_env

    env, params = make_env(TrainConfig(**TINY))
    env_c = compact_env(env, 8)
    assert env_c.observe.slots == 8 and env.observe != env_c.observe and env_c != env
    with pytest.raises(ValueError, match="replay_obs"):
        from tests.train.toy_env import MatchEnv

        compact_env(MatchEnv(), 8)
