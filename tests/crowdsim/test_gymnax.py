"""The env is a gymnax Environment: gymnax's own wrappers run on it, and its spaces are true;
``make(name, flat_obs=True)`` is the same env with array observations."""

import functools

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnax.environments import environment as gymnax_env
from gymnax.environments import spaces
from gymnax.wrappers import FlattenObservationWrapper, GymnaxToGymWrapper, LogWrapper

import crowdsim
from crowdsim.env import grid_bounds
from crowdsim.observation import ObsConfig
from crowdsim.wrappers import ArrayObservationWrapper, flatten_observation, unflatten_observation

ENV, PARAMS = crowdsim.make("intersection-3way")
FLAT_ENV, _ = crowdsim.make("intersection-3way", flat_obs=True)
N_FLAT = 3 * 40 * 30 + 1
SHORT = PARAMS.replace(max_steps_in_episode=jnp.int32(60))  # episodes end within the rollouts


def test_the_env_and_its_spaces_are_gymnax_classes():
    assert isinstance(ENV, gymnax_env.Environment)
    assert isinstance(ENV.action_space(PARAMS), spaces.Discrete)
    obs_space = ENV.observation_space(PARAMS)
    assert isinstance(obs_space, spaces.Dict)
    assert all(isinstance(s, spaces.Box) for s in obs_space.spaces.values())


def _random_rollout(env, params, n_envs, n_steps, key):
    """Observations f[n_steps + 1, n_envs, ...] of a vmapped scan of env.step under random
    actions biased to full throttle (so the car moves), and the infos of every step."""
    k_reset, k_loop = jax.random.split(key)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, n_envs), params)

    def body(carry, k):
        obs, state = carry
        k_act, k_step = jax.random.split(k)
        action = jnp.where(jax.random.uniform(k_act, (n_envs,)) < 0.7, 3,
                           jax.random.randint(k_act, (n_envs,), 0, 4))
        obs, state, reward, te, tr, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(k_step, n_envs), state, action, params)
        return (obs, state), (obs, reward, te | tr, info)

    _, out = jax.lax.scan(body, (obs, state), jax.random.split(k_loop, n_steps))
    first = jax.tree.map(lambda x: x[None], obs)
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), first, out[0]), out[1:]


@pytest.mark.parametrize("obs_config", [ObsConfig(),
                                        ObsConfig(subcell=True, velocity=True, path=True)],
                         ids=["paper-3-layers", "offsets-velocities-and-path"])
def test_every_observation_lies_in_the_observation_space(obs_config):
    params = PARAMS.replace(obs=obs_config)
    space = ENV.observation_space(params)
    assert space.shape == obs_config.shape
    rollout = jax.jit(lambda k: _random_rollout(ENV, params, 8, 240, k))
    obs, (_, _, info) = rollout(jax.random.key(3))
    # The checks jitted and read in NumPy: a few programs rather than one per jnp op.
    contains = jax.jit(jax.vmap(space.contains))
    in_space = jax.jit(jax.vmap(jax.vmap(space.contains)))
    assert np.all(np.asarray(in_space(obs))), "an observation lies outside the env's own space"
    assert float(np.max(np.asarray(obs.speed))) > 3.0  # the car did move
    final = info["final_observation"]
    assert np.all(np.asarray(in_space(final)))
    grid = np.asarray(obs.grid)
    assert grid[:, :, 1].max() > 3.0  # relative speeds well above 1 were seen
    if obs_config.velocity:  # walking speeds reach 1.8 m/s: the layers exceed +-0.5
        first = 3 + 2 * obs_config.subcell
        assert np.abs(grid[:, :, first:first + 2]).max() > 0.5
    if obs_config.path:  # the path ahead is always in view
        assert grid[:, :, -1].sum(axis=(-2, -1)).min() > 0
    # and the bounds are tight where they should be: outside them is outside the space
    bad = jax.tree.map(lambda x: np.asarray(x)[0].copy(), obs)  # the first step's observations
    bad.grid[0, 1] += 400.0
    assert not bool(contains(bad)[0])


@functools.cache
def _log_rollouts():
    """The same vmapped rollout (4 envs, 150 steps, key 0; episodes of at most 60 steps) of
    LogWrapper(env) and of LogWrapper(FlattenObservationWrapper(flat env)), in NumPy."""
    key = jax.random.key(0)
    structured = jax.jit(lambda k: _random_rollout(LogWrapper(ENV), SHORT, 4, 150, k))(key)
    flat_env = LogWrapper(FlattenObservationWrapper(FLAT_ENV))
    flat = jax.jit(lambda k: _random_rollout(flat_env, SHORT, 4, 150, k))(key)
    return jax.device_get(structured), jax.device_get(flat)


def test_log_wrapper_in_a_vmapped_scan_reports_the_env_returns():
    (_, (reward, done, info)), _ = _log_rollouts()
    assert done.any()
    # at every end of episode the wrapper's return is the env's own episode return
    np.testing.assert_allclose(info["returned_episode_returns"][done],
                               info["episode_return"][done], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(info["returned_episode_lengths"][done],
                                  info["episode_length"][done])
    assert reward.dtype == np.float32


def test_log_wrapper_on_the_flat_env_logs_the_summed_rewards():
    _, (_, (reward, done, info)) = _log_rollouts()
    assert done.sum() >= 4
    summed = np.zeros(reward.shape[1], np.float32)  # the rewards of each env's episode so far
    for t in range(reward.shape[0]):
        summed += reward[t]
        ended = done[t]
        np.testing.assert_allclose(info["returned_episode_returns"][t][ended], summed[ended],
                                   rtol=1e-6, atol=1e-5)
        summed[ended] = 0.0
    np.testing.assert_array_equal(info["returned_episode_lengths"][done],
                                  info["episode_length"][done])


def test_the_flat_env_observes_the_structured_env_bit_for_bit():
    (obs, (reward, done, info)), (flat, (flat_reward, flat_done, flat_info)) = _log_rollouts()
    assert flat.shape == (151, 4, N_FLAT) and flat.dtype == np.float32
    assert flat_info["final_observation"].shape == (150, 4, N_FLAT)
    as_flat = jax.jit(flatten_observation)
    # the grid in C order, then the speed: the layout gymnax's FlattenObservationWrapper assumes
    first = np.concatenate([obs.grid[0, 0].ravel(), obs.speed[0, 0][None]])
    np.testing.assert_array_equal(flat[0, 0], first)
    np.testing.assert_array_equal(flat, np.asarray(as_flat(obs)))
    np.testing.assert_array_equal(flat_info["final_observation"],
                                  np.asarray(as_flat(info["final_observation"])))
    np.testing.assert_array_equal(flat_reward, reward)
    np.testing.assert_array_equal(flat_done, done)
    # and back: unflatten_observation is the exact inverse
    back = jax.jit(lambda f: unflatten_observation(f, PARAMS.obs))(flat)
    np.testing.assert_array_equal(np.asarray(back.grid), obs.grid)
    np.testing.assert_array_equal(np.asarray(back.speed), obs.speed)
    # every observation lies in the flat space, and a cell out of its bounds does not
    space = FLAT_ENV.observation_space(SHORT)
    in_space = jax.jit(jax.vmap(jax.vmap(space.contains)))
    assert np.all(np.asarray(in_space(flat)))
    assert np.all(np.asarray(in_space(flat_info["final_observation"])))
    bad = flat[:1].copy()
    bad[0, 0, 40 * 30] += 400.0  # a relative speed of 400 m/s
    bad[0, 1, -1] = -1.0  # a negative speed
    np.testing.assert_array_equal(np.asarray(in_space(bad)), [[False, False, True, True]])


def test_the_flat_env_keeps_the_gymnax_api():
    space = FLAT_ENV.observation_space(PARAMS)
    assert isinstance(FLAT_ENV, ArrayObservationWrapper)
    assert isinstance(space, spaces.Box) and space.shape == (N_FLAT,)
    assert space.dtype == jnp.float32
    low, high = grid_bounds(PARAMS.obs, PARAMS.sim.vehicle.max_speed)
    np.testing.assert_array_equal(np.asarray(space.low), np.append(low.ravel(), 0.0))
    np.testing.assert_array_equal(np.asarray(space.high),
                                  np.append(high.ravel(), PARAMS.sim.vehicle.max_speed))
    assert FLAT_ENV.observation_space().shape == (N_FLAT,)  # params default to default_params
    assert isinstance(FLAT_ENV.action_space(PARAMS), spaces.Discrete)
    assert FLAT_ENV.action_space(PARAMS).n == FLAT_ENV.num_actions == 4
    assert FLAT_ENV.name == ENV.name
    assert jax.tree.structure(FLAT_ENV.default_params) == jax.tree.structure(PARAMS)
    # step_env (no auto-reset), reset_env and get_obs observe flat too
    @jax.jit
    def no_auto_reset(key):
        obs, state = FLAT_ENV.reset_env(key, PARAMS)
        obs2, state, _, _, info = FLAT_ENV.step_env(key, state, 3, PARAMS)
        return obs, obs2, FLAT_ENV.get_obs(state, PARAMS), info

    obs, obs2, again, info = no_auto_reset(jax.random.key(2))
    assert obs.shape == obs2.shape == (N_FLAT,) and "final_observation" not in info
    np.testing.assert_array_equal(np.asarray(again), np.asarray(obs2))
    assert float(obs2[-1]) == pytest.approx(0.2)


def test_flatten_observation_wrapper_runs_on_the_flat_env():
    env = FlattenObservationWrapper(FLAT_ENV)
    space = env.observation_space(PARAMS)
    assert isinstance(space, spaces.Box) and space.shape == (N_FLAT,)

    @jax.jit
    def reset_and_step(key):  # reset, then 5 steps at full throttle, of both envs
        def run(env, ravel):
            obs, state = env.reset(key, PARAMS)

            def body(state, k):
                obs, state, _, _, _, info = env.step(k, state, 3, PARAMS)
                return state, (ravel(obs), ravel(info["final_observation"]))

            _, steps = jax.lax.scan(body, state, jax.random.split(key, 5))
            return ravel(obs), steps

        def ravel(o):
            return jnp.concatenate([o.grid.ravel(), o.speed[None]])

        return run(env, lambda o: o), run(ENV, ravel)

    (obs, (steps, finals)), (ref, (ref_steps, ref_finals)) = jax.device_get(
        reset_and_step(jax.random.key(5)))
    assert obs.shape == space.shape and steps.shape == finals.shape == (5, N_FLAT)
    np.testing.assert_array_equal(obs, ref)
    np.testing.assert_array_equal(steps, ref_steps)
    np.testing.assert_array_equal(finals, ref_finals)
    assert steps[0, -1] == pytest.approx(0.2)  # the speed is the last entry


def test_gymnax_to_gym_wrapper_converts_the_spaces_and_steps():
    env = GymnaxToGymWrapper(ENV, PARAMS, seed=0)
    assert isinstance(env.action_space, gymnasium.spaces.Discrete) and env.action_space.n == 4
    obs_space = env.observation_space
    assert isinstance(obs_space, gymnasium.spaces.Dict)
    assert obs_space["grid"].shape == (3, 40, 30) and obs_space["speed"].shape == ()
    obs, _ = env.reset(seed=1)
    assert obs.grid.shape == (3, 40, 30)
    obs, reward, terminated, truncated, info = env.step(3)
    assert float(obs.speed) == pytest.approx(0.2) and not bool(terminated | truncated)


def test_gymnax_to_gym_wrapper_runs_the_flat_env():
    params = PARAMS.replace(max_steps_in_episode=jnp.int32(20))
    env = GymnaxToGymWrapper(FLAT_ENV, params, seed=0)  # deep-copies the wrapped env
    ref = GymnaxToGymWrapper(ENV, params, seed=0)
    space = env.observation_space
    assert isinstance(space, gymnasium.spaces.Box) and space.shape == (N_FLAT,)
    assert space.dtype == np.float32 and env.action_space.n == 4
    as_flat = jax.jit(flatten_observation)
    obs, _ = env.reset(seed=1)
    ref_obs, _ = ref.reset(seed=1)
    ends = 0
    for t in range(30):  # past the 20-step time limit: one auto-reset at least
        obs = np.asarray(obs)
        assert space.contains(obs), f"step {t}: the observation lies outside the space"
        np.testing.assert_array_equal(obs, np.asarray(as_flat(ref_obs)))
        action = 3 if t % 4 else 1
        obs, reward, terminated, truncated, info = env.step(action)
        ref_obs, ref_reward, *_ = ref.step(action)
        assert float(reward) == float(ref_reward)
        np.testing.assert_array_equal(np.asarray(info["final_observation"]).shape, (N_FLAT,))
        ends += bool(terminated | truncated)
    assert ends >= 1


@pytest.mark.parametrize("value", ["yes", 1, None])
def test_make_rejects_a_flat_obs_that_is_not_a_bool(value):
    with pytest.raises(TypeError, match=r"flat_obs: expected True or False, got ") as err:
        crowdsim.make("intersection-3way", flat_obs=value)
    assert repr(value) in str(err.value)


def test_unflatten_observation_rejects_a_vector_of_another_grid():
    with pytest.raises(ValueError, match=r"flat: expected a last axis of 3601 .* \(2, 3600\)"):
        unflatten_observation(np.zeros((2, 3600), np.float32), PARAMS.obs)
