"""The controller's environment, a gymnax 1.0 ``Environment`` with gymnax ``spaces``.

Usage, as with gymnax (and its wrappers: ``LogWrapper``, ``GymnaxToGymWrapper``; with
:class:`crowdsim.wrappers.ArrayObservationWrapper`, ``FlattenObservationWrapper`` too)::

    env, params = crowdsim.make("intersection-3way")    # or IntersectionEnv(), .default_params
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

Observation
    :class:`~crowdsim.observation.Observation`, a pytree ``(grid f32[3, 40, 30], speed f32[])``:
    the ego-centric grid of :mod:`crowdsim.observation` and the ego speed (m/s). Batched envs
    give ``grid f32[B, 3, 40, 30]`` and ``speed f32[B]``. :meth:`IntersectionEnv.observation_space`
    describes both: a gymnax ``spaces.Dict`` of two ``spaces.Box`` (``.spaces["grid"]``,
    ``.spaces["speed"]``; its ``.shape`` is the grid's), bounds from each layer's definition.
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

Dynamics per step: the car follows its path under the chosen throttle; pedestrians walk (they
never walk into the car's body, and leave at exits: see :mod:`crowdsim.scenarios`); late
pedestrians appear; contact, goal, speed and the reward are evaluated on the new state.

Every method is a pure function of its arguments; jit it, vmap it over keys/states (and over
params of one scenario kind), scan it over steps.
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
from crowdsim.geometry import box_disc_distance, to_local
from crowdsim.observation import ObsConfig, Observation, footprint_mask, observe
from crowdsim.pedestrians import destination_index
from crowdsim.reward import bumper_distances, conditional_reward
from crowdsim.scenarios import SCENARIOS, EnvParams, make_params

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
    [-v_ped_max, v_ped_max] m/s (see :mod:`crowdsim.observation`).
    """
    bounds = [(0.0, 1.0), (0.0, MAX_PED_SPEED + max_car_speed), (-180.0, 180.0)]
    if obs.subcell:
        bounds += [(-0.5, 0.5)] * 2
    if obs.velocity:
        bounds += [(-MAX_PED_SPEED, MAX_PED_SPEED)] * 2
    low = np.empty(obs.shape, np.float32)
    high = np.empty(obs.shape, np.float32)
    for layer, (lo, hi) in enumerate(bounds):
        low[layer], high[layer] = lo, hi
    return low, high


@struct.dataclass
class EnvState:
    """One env's state; episode statistics are reduced in place (no history is kept)."""

    car: veh_lib.Vehicle
    peds: ped_lib.Pedestrians  # P slots; ``active`` = present and already arrived
    present: jax.Array  # bool[P]: the slot takes part in this episode (and has not left)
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
    intersection). See the module docstring for observation, action, reward, termination.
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
        return observe(state.car, state.peds, params.obs, footprint)

    def _initial_state(self, key, params: EnvParams) -> EnvState:
        # One threefry draw per reset; the per-slot numbers come from a cheap integer hash of
        # it (the same mixer as the pedestrians' destinations). A reset runs at every step of
        # every env under auto-reset, and P threefry draws per field would cost more than the
        # step itself.
        seed = jax.random.bits(key, (2,), jnp.uint32)
        n_slots = params.slot_arrival_step.shape[0]
        slot = jnp.arange(n_slots, dtype=jnp.uint32)

        def bits(stream: int):
            x = ped_lib.hash_u32(seed[0] ^ (slot * jnp.uint32(0x9E3779B9) + jnp.uint32(stream)))
            return ped_lib.hash_u32(x ^ seed[1])

        def unit(b):  # u32 -> f32 uniform in [0, 1)
            return (b >> 8).astype(jnp.float32) * jnp.float32(2.0**-24)

        initial = params.slot_arrival_step == 0
        if params.spawn_mode == "uniform":
            span = (params.n_initial_max - params.n_initial_min + 1).astype(jnp.uint32)
            n0 = params.n_initial_min + (ped_lib.hash_u32(seed[1]) % span).astype(jnp.int32)
            rank = jnp.cumsum(initial.astype(jnp.int32)) - 1  # among the initial slots
            present = ~initial | (rank < n0)
            cdf = jnp.cumsum(params.group_weight)
            group = jnp.searchsorted(cdf, unit(bits(1)) * cdf[-1], side="right")
            group = jnp.minimum(group, params.points.shape[0] - 1).astype(jnp.int32)
        elif params.spawn_mode == "demand":
            group = jnp.maximum(params.slot_group, 0)
            present = (params.slot_group >= 0) & (unit(bits(2)) < params.slot_presence)
        else:
            raise ValueError(f"spawn_mode: unknown mode {params.spawn_mode!r}")
        # They appear at one of their group's spawn points (the first n_spawn_points of it) and
        # walk to its points in the order of ped_lib's destination hash of their seed.
        start = (bits(3) % params.n_spawn_points[group].astype(jnp.uint32)).astype(jnp.int32)
        lo, hi = ped_lib.SPEED_RANGE_MPS
        ped_seed = bits(5)
        leg = jnp.zeros(n_slots, jnp.uint32)
        dest = params.points[
            group, ped_lib.destination_index(ped_seed, leg, params.n_points[group])
        ]
        peds = ped_lib.Pedestrians(
            pos=params.points[group, start],
            dest=dest,
            speed=jnp.float32(lo) + jnp.float32(hi - lo) * unit(bits(4)),
            active=present & initial,
            group=group,
            leg=leg,
            seed=ped_seed,
            waiting=jnp.zeros(n_slots, bool),
        )
        f32 = jnp.float32
        return EnvState(
            car=veh_lib.start_on(params.route),
            peds=peds,
            present=present,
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
        sim = params.sim
        vp = sim.vehicle
        dt = 1.0 / sim.fps
        car = veh_lib.step(state.car, veh_lib.throttle_of(action), params.route, vp, dt)
        peds = ped_lib.step(state.peds, params.points, params.n_points, dt)
        if sim.pedestrians_yield:
            zone = sim.yield_zone(car.speed)
            peds = ped_lib.yield_to_car(state.peds, peds, car.pos, car.yaw, zone, dt)
        old = state.peds
        arrived = peds.leg != old.leg  # reached the destination it walked to
        if params.avoid_car:
            peds, blocked = _keep_off_the_car(old, peds, car, params)
            arrived &= ~blocked
        # Those that reached an exit point of their group leave the scene.
        reached = destination_index(old.seed, old.leg, params.n_points[old.group])
        left = old.active & arrived & (reached >= params.n_spawn_points[old.group])
        present = state.present & ~left
        time = state.time + 1
        peds = peds.replace(active=present & (params.slot_arrival_step <= time))

        local = to_local(peds.pos, car.pos, car.yaw)
        gap = box_disc_distance(local, 0.5 * vp.length_m, 0.5 * vp.width_m) - ped_lib.RADIUS_M
        closest = jnp.min(jnp.where(peds.active, gap, jnp.inf), initial=jnp.inf)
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
            present=present,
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


def _keep_off_the_car(old, moved, car, params: EnvParams):
    """Pedestrians never step towards the car body once within ``avoid_margin_m`` of it.

    A pedestrian whose move would bring its edge closer to the car body (the car where it is
    after this frame) than ``avoid_margin_m``, and closer than it already was, stays where it
    is and turns to its next destination. Moves that keep or widen the gap are free, so one
    the car came up to can walk away, but nobody walks into a standing car, from any side
    (an earlier rule only stopped pedestrians entering a box around the car, so one the car
    had stopped beside walked on into its side). The car can still drive into somebody.

    Returns (pedestrians, blocked bool[P]).
    """
    vp = params.sim.vehicle
    half_l, half_w = 0.5 * vp.length_m, 0.5 * vp.width_m

    def gap(pos):  # f32[P] m: pedestrian edge to the car body
        local = to_local(pos, car.pos, car.yaw)
        return box_disc_distance(local, half_l, half_w) - ped_lib.RADIUS_M

    g_old, g_new = gap(old.pos), gap(moved.pos)
    blocked = (g_new < params.avoid_margin_m) & (g_new < g_old) & old.active
    leg = moved.leg + blocked.astype(jnp.uint32)
    turn = params.points[
        moved.group, ped_lib.destination_index(moved.seed, leg, params.n_points[moved.group])
    ]
    peds = moved.replace(
        pos=jnp.where(blocked[:, None], old.pos, moved.pos),
        dest=jnp.where(blocked[:, None], turn, moved.dest),
        leg=leg,
        waiting=moved.waiting | blocked,
    )
    return peds, blocked


def make(scenario: str = "intersection-3way", **scenario_kwargs: Any):
    """(env, default params) of a named scenario, as ``gymnax.make`` returns them."""
    env = IntersectionEnv(scenario, **scenario_kwargs)
    return env, env.default_params
