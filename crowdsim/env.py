"""The controller's environment, a gymnax 1.0 ``Environment`` with gymnax ``spaces``.

Usage, as with gymnax (and its wrappers: ``LogWrapper``, ``GymnaxToGymWrapper``; with
``make(..., flat_obs=True)``, :class:`crowdsim.wrappers.ArrayObservationWrapper` of the env,
``FlattenObservationWrapper`` too)::

    env, params = crowdsim.make("intersection-3way")    # or IntersectionEnv(), .default_params
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

Observation
    :class:`~crowdsim.observation.Observation`, a pytree ``(grid f32[3, 40, 30], speed f32[])``:
    the ego-centric grid of :mod:`crowdsim.observation` and the ego speed (m/s). Batched envs
    give ``grid f32[B, 3, 40, 30]`` and ``speed f32[B]``. :meth:`IntersectionEnv.observation_space`
    describes both: a gymnax ``spaces.Dict`` of two ``spaces.Box`` (``.spaces["grid"]``,
    ``.spaces["speed"]``; its ``.shape`` is the grid's), bounds from each layer's definition.
    With ``make(name, flat_obs=True)``: one f32[L * rows * cols + 1] array (f32[3601]; the grid
    in C order, then the speed) in a ``spaces.Box`` of the same bounds, flattened alike.
Action
    i32[] in {0, 1, 2, 3}: throttle -1.0, -0.4, +0.2, +1.0 (:data:`crowdsim.ACTION_THROTTLE`);
    steering follows the scenario's waypoints (pure pursuit in :mod:`crowdsim.vehicle`).
Reward
    f32[], the conditional reward of :mod:`crowdsim.reward`.
Termination and truncation (bool[] each, never both)
    terminated: a pedestrian touches the car (collision) or the car reached the end of its path
    (goal: the left turn is completed); truncated: ``max_steps_in_episode`` steps (45 s at
    15 FPS for the intersections) passed without either. A Double DQN bootstraps on truncation.
Auto-reset
    :meth:`IntersectionEnv.step` resets an env whose episode ended, with a key split from the
    step key; ``info["final_observation"]`` is the observation of the terminal state,
    ``info["terminated"]``/``info["truncated"]`` repeat the two flags. The other
    ``info`` fields (f32[]/bool[]/i32[]) describe the episode that ended at this step (when
    ``info["done"]``; otherwise the episode so far): ``collision``, ``goal``, ``success`` (goal,
    no collision, speed limit never exceeded), ``timeout``, ``speeding`` (the limit was exceeded
    at some step), ``crossing_time_s`` (episode duration), ``mean_speed`` (m/s, over its steps),
    ``min_distance_m`` (closest approach of a pedestrian to the car body, inf if none),
    ``mean_closest_distance_m`` (per-step distance to the closest pedestrian, averaged over the
    steps that had one; nan if none), ``episode_return``, ``episode_length`` (steps).

Dynamics per step: :func:`crowdsim.world.frame_step`, the frame step of the Monte Carlo engine:
the car follows its path under the chosen throttle; pedestrians walk by the walker model of
:mod:`crowdsim.pedestrians` (they stop and check at the kerb, never walk into the car's body,
and leave at exits); late pedestrians appear; contact, goal, speed and the reward are evaluated
on the new state. ``info["contacts"]`` counts the pedestrians that started touching the car at
this step, as the engine counts collisions. The town scenario is the engine's traversal: reset
with the engine's run key and driven by the same actions, an episode is that run.

Every method is a pure function of its arguments; jit it, vmap it over keys/states and over
params (of any scenarios, stacked by :func:`crowdsim.scenarios.stack`), scan it over steps.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from gymnax.environments import environment as gymnax_env
from gymnax.environments import spaces

from crowdsim import pedestrians as ped_lib
from crowdsim import vehicle as veh_lib
from crowdsim.observation import ObsConfig, Observation, footprint_mask, observe
from crowdsim.reward import bumper_distances, conditional_reward
from crowdsim.scenarios import SCENARIOS, EnvParams, make_params
from crowdsim.world import frame_step, spawn
from crowdsim.wrappers import ArrayObservationWrapper

MAX_PED_SPEED = ped_lib.SPEED_RANGE_MPS[1]  # m/s; with the car top speed, bounds relative speed


class ObservationSpace(spaces.Dict):
    """gymnax ``Dict`` space of the :class:`Observation` pytree: ``{"grid": Box, "speed": Box}``.

    ``contains`` and gymnax's converters (``gymnax_space_to_gym_space``) see it as the Dict it
    is; ``sample`` returns an :class:`Observation`; ``shape``/``dtype`` are the grid's.
    """

    def __init__(self, grid: spaces.Box, speed: spaces.Box):
        super().__init__({"grid": grid, "speed": speed})
        self.shape = grid.shape
        self.dtype = grid.dtype

    def sample(self, key) -> Observation:
        k_grid, k_speed = jax.random.split(key)
        return Observation(
            grid=self.spaces["grid"].sample(k_grid), speed=self.spaces["speed"].sample(k_speed)
        )


def grid_bounds(obs: ObsConfig, max_car_speed: float) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) f32[L, rows, cols] of every grid cell, from the layers' definitions.

    occupancy in [0, 1]; |v_ped - v_ego| in [0, v_ped_max + v_car_max] m/s; relative heading in
    [-180, 180] degrees; sub-cell offsets in [-0.5, 0.5] cells; own velocity components in
    [-v_ped_max, v_ped_max] m/s; path in [0, 1] (see :mod:`crowdsim.observation`).
    """
    bounds = [(0.0, 1.0), (0.0, MAX_PED_SPEED + max_car_speed), (-180.0, 180.0)]
    if obs.subcell:
        bounds += [(-0.5, 0.5)] * 2
    if obs.velocity:
        bounds += [(-MAX_PED_SPEED, MAX_PED_SPEED)] * 2
    if obs.path:
        bounds += [(0.0, 1.0)]
    low = np.empty(obs.shape, np.float32)
    high = np.empty(obs.shape, np.float32)
    for layer, (lo, hi) in enumerate(bounds):
        low[layer], high[layer] = lo, hi
    return low, high


@struct.dataclass
class EnvState:
    """One env's state; episode statistics are reduced in place (no history is kept)."""

    car: veh_lib.Vehicle
    peds: ped_lib.Pedestrians  # P slots; ``active`` = in the scene now
    touching: jax.Array  # bool[P]: touching the car body after the last step
    time: jax.Array  # i32[]: steps taken in this episode
    speeding: jax.Array  # bool[]: the speed limit was exceeded at some step
    min_gap_m: jax.Array  # f32[]: closest pedestrian-to-car-body distance so far (inf: none)
    gap_sum_m: jax.Array  # f32[]: sum over steps of the closest distance (steps that had one)
    gap_steps: jax.Array  # i32[]: steps that had an active pedestrian
    speed_sum: jax.Array  # f32[]: sum of the ego speed over steps, m/s
    episode_return: jax.Array  # f32[]: undiscounted sum of rewards


class IntersectionEnv(gymnax_env.Environment[EnvState, EnvParams]):
    """The controller's env on a scenario of :mod:`crowdsim.scenarios` (intersections or town).

    A :class:`gymnax.environments.environment.Environment`: ``reset`` is gymnax's, ``step``
    keeps gymnax's contract and auto-reset, ``step_env``/``reset_env`` are the env's own.
    scenario: one of :data:`crowdsim.scenarios.SCENARIOS`; scenario_kwargs go to its builder
    (e.g. ``path``, ``day``, ``time`` for "town"; ``episode_s``, ``initial_range`` for an
    intersection). Observations are :class:`Observation` pytrees (grid f32[L, rows, cols],
    speed f32[] m/s; f32[3, 40, 30] by default), or f32[L * rows * cols + 1] arrays through
    ``make(scenario, flat_obs=True)``. See the module docstring for observation, action,
    reward, termination.
    """

    def __init__(self, scenario: str = "intersection-3way", **scenario_kwargs: Any):
        if scenario not in SCENARIOS:
            raise ValueError(
                f"scenario: unknown scenario {scenario!r}; expected one of {list(SCENARIOS)}"
            )
        self.scenario = scenario
        self._scenario_kwargs = scenario_kwargs

    @functools.cached_property
    def _default_params(self) -> EnvParams:
        return make_params(self.scenario, **self._scenario_kwargs)

    @property
    def default_params(self) -> EnvParams:
        return self._default_params

    @property
    def name(self) -> str:
        return f"crowdsim-{self.scenario}"

    @property
    def num_actions(self) -> int:
        return len(veh_lib.ACTION_THROTTLE)

    def action_space(self, params: EnvParams | None = None) -> spaces.Discrete:
        return spaces.Discrete(self.num_actions)

    def observation_space(self, params: EnvParams | None = None) -> ObservationSpace:
        params = self.default_params if params is None else params
        vp = params.sim.vehicle
        low, high = grid_bounds(params.obs, vp.max_speed)
        return ObservationSpace(
            grid=spaces.Box(jnp.asarray(low), jnp.asarray(high), params.obs.shape, jnp.float32),
            speed=spaces.Box(0.0, vp.max_speed, (), jnp.float32),
        )

    @functools.partial(jax.jit, static_argnames=("self",))
    def step(self, key, state: EnvState, action, params: EnvParams | None = None):
        """One step with auto-reset: (obs, state, reward, terminated, truncated, info).

        As gymnax's ``Environment.step`` (``info`` gains ``terminated``, ``truncated`` and
        ``final_observation``), except that truncation is never reported together with
        termination, and the grid is built once, of the state kept (the same result as
        selecting between two grids, one pass over them cheaper).
        """
        if params is None:
            params = self.default_params
        key_step, key_reset = jax.random.split(key)
        obs_st, state_st, reward, terminated, truncated, info = self._transition(
            key_step, state, action, params
        )
        done = terminated | truncated
        state_re = self._initial_state(key_reset, params)
        state = jax.tree.map(lambda r, s: jnp.where(done, r, s), state_re, state_st)
        info = {**info, "terminated": terminated, "truncated": truncated,
                "final_observation": obs_st}
        return self.get_obs(state, params), state, reward, terminated, truncated, info

    def step_env(self, key, state: EnvState, action, params: EnvParams):
        """One step without auto-reset, gymnax's contract: (obs, state, reward, terminated,
        info); ``info["truncated"]`` says whether the time limit ended the episode."""
        obs, state, reward, terminated, truncated, info = self._transition(
            key, state, action, params
        )
        return obs, state, reward, terminated, {**info, "truncated": truncated}

    def reset_env(self, key, params: EnvParams):
        state = self._initial_state(key, params)
        return self.get_obs(state, params), state

    def is_truncated(self, state: EnvState, params: EnvParams) -> jax.Array:
        """bool[]: the episode has used its ``max_steps_in_episode`` steps."""
        return state.time >= params.max_steps_in_episode

    def get_obs(self, state: EnvState, params: EnvParams) -> Observation:
        vp = params.sim.vehicle
        footprint = footprint_mask(params.obs, vp.length_m, vp.width_m)
        return observe(state.car, state.peds, params.obs, footprint, params.route)

    def _initial_state(self, key, params: EnvParams) -> EnvState:
        # The spawn routine of every world (crowdsim.world.spawn): one threefry draw per
        # reset, then an integer hash per slot (a reset runs at every step of every env under
        # auto-reset, and P threefry draws per field would cost more than the step itself).
        car, peds = spawn(key, params.scene)
        f32 = jnp.float32
        return EnvState(
            car=car,
            peds=peds,
            touching=jnp.zeros(peds.active.shape, bool),
            time=jnp.asarray(0, jnp.int32),
            speeding=jnp.asarray(False),
            min_gap_m=jnp.asarray(jnp.inf, f32),
            gap_sum_m=jnp.asarray(0.0, f32),
            gap_steps=jnp.asarray(0, jnp.int32),
            speed_sum=jnp.asarray(0.0, f32),
            episode_return=jnp.asarray(0.0, f32),
        )

    def _transition(self, key, state: EnvState, action, params: EnvParams):
        del key  # given the state, a step is deterministic (destinations come from a hash)
        vp = params.sim.vehicle
        dt = 1.0 / params.sim.fps
        car, peds, gap = frame_step(state.car, state.peds, state.time, action, params.scene,
                                    params.sim)
        time = state.time + 1
        touching = gap <= 0.0
        closest = jnp.min(gap, initial=jnp.inf)
        collision = closest <= 0.0
        goal = car.arrived
        speeding = state.speeding | (car.speed > vp.speed_limit)
        d_left, d_right = bumper_distances(
            car.pos, car.yaw, peds.pos, peds.active, vp.length_m, vp.width_m, params.reward.d2
        )
        reward = conditional_reward(
            collision, car.speed, state.car.speed, d_left, d_right,
            car.progress_m - state.car.progress_m, params.reward,
        )
        terminated = collision | goal
        truncated = (time >= params.max_steps_in_episode) & ~terminated

        seen = jnp.isfinite(closest)
        new = EnvState(
            car=car,
            peds=peds,
            touching=touching,
            time=time,
            speeding=speeding,
            min_gap_m=jnp.minimum(state.min_gap_m, jnp.maximum(closest, 0.0)),
            gap_sum_m=state.gap_sum_m + jnp.where(seen, jnp.maximum(closest, 0.0), 0.0),
            gap_steps=state.gap_steps + seen.astype(jnp.int32),
            speed_sum=state.speed_sum + car.speed,
            episode_return=state.episode_return + reward,
        )
        steps = time.astype(jnp.float32)
        info = {
            "done": terminated | truncated,
            "collision": collision,
            # pedestrians that started touching the car this step (the engine's count)
            "contacts": jnp.sum(touching & ~state.touching, dtype=jnp.int32),
            "goal": goal,
            "success": goal & ~collision & ~speeding,
            "timeout": truncated,
            "speeding": speeding,
            "crossing_time_s": steps * jnp.float32(dt),
            "mean_speed": new.speed_sum / steps,
            "min_distance_m": new.min_gap_m,
            "mean_closest_distance_m": jnp.where(
                new.gap_steps > 0, new.gap_sum_m / jnp.maximum(new.gap_steps, 1), jnp.nan
            ).astype(jnp.float32),
            "episode_return": new.episode_return,
            "episode_length": time,
        }
        return self.get_obs(new, params), new, reward, terminated, truncated, info


def make(scenario: str = "intersection-3way", *, flat_obs: bool = False, **scenario_kwargs: Any):
    """(env, default params) of a named scenario, as ``gymnax.make`` returns them.

    flat_obs: False gives the :class:`IntersectionEnv`, whose observations are
    :class:`Observation` pytrees ``(grid f32[L, rows, cols], speed f32[])`` (f32[3, 40, 30] and
    f32[] by default); True gives it wrapped in
    :class:`crowdsim.wrappers.ArrayObservationWrapper`: observations f32[L * rows * cols + 1]
    (the grid in C order, then the speed; f32[3601] by default) in a gymnax ``spaces.Box``, for
    gymnax's ``FlattenObservationWrapper``/``LogWrapper`` and array-based networks
    (:func:`crowdsim.wrappers.unflatten_observation` gives the pytree back).
    scenario_kwargs go to the scenario's builder (``obs=ObsConfig(...)``, ``path=``, ...).
    """
    if not isinstance(flat_obs, bool):
        raise TypeError(f"flat_obs: expected True or False, got {flat_obs!r} "
                        f"({type(flat_obs).__name__})")
    env = IntersectionEnv(scenario, **scenario_kwargs)
    params = env.default_params
    if flat_obs:
        env = ArrayObservationWrapper(env)
    return env, params
