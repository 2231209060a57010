"""Mixed-world training: one batch of envs whose episodes are drawn from several worlds.

The controller drives the town's Monte Carlo runs, so it is trained there too. A
:class:`MixedWorldEnv` wraps the learner's env (:class:`train.shaping.TrainingEnv`); its params
are a :class:`WorldPool`: many scenarios' :class:`crowdsim.scenarios.EnvParams` stacked
(:func:`crowdsim.scenarios.stack`) with a probability each. At every reset, auto-resets
included, an env draws the world of its next episode from the pool, so each env of the batch
follows its own world and changes world between episodes.

The pool of :func:`world_pool`: the training scenario (``TrainConfig.scenario``, the 3-way
intersection) with probability ``1 - town_fraction``, and ``town_pool`` town worlds sharing
``town_fraction``. A town world is a stretch of ``town_stretch_m`` metres of one path (A, B or
C), starting anywhere along it, at a day and time of the week: traversals drawn uniformly from
the experiment's 147, as often as the experiment runs each. Its crowd is the traversal's
(the demand model's pedestrians of that day and time, placed as the Monte Carlo engine places
them); its episode lasts ``horizon_factor`` x the stretch's free-flow time, as the engine's.

Keys: ``python -m eval`` simulates run r of traversal t from
``fold_in(fold_in(key(seed), t), r)``, t < 147. Every episode here starts from a key derived
from :func:`training_root`, ``fold_in(key(seed), TRAINING_KEY_TAG)`` with a tag no traversal
index reaches, so no training episode is a run of the experiment for any seed (tested on the
keys themselves).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from crowdsim import vehicle as veh_lib
from crowdsim.arrays import device_array
from crowdsim.demand import DAYS, TIMES, load_demand
from crowdsim.geometry import polyline_length
from crowdsim.rollout import SimConfig, build_world
from crowdsim.scenarios import N_WAYPOINTS, EnvParams, resample_n, stack
from crowdsim.town import Town, load_town

TRAINING_KEY_TAG = 2**31 - 1  # folded into key(seed): far beyond any traversal index


def training_root(seed: int):
    """The key every mixed-world training episode is derived from (never an experiment root)."""
    return jax.random.fold_in(jax.random.key(seed), jnp.uint32(TRAINING_KEY_TAG))


@struct.dataclass
class WorldPool:
    """Params of a :class:`MixedWorldEnv`: N worlds and how often each is drawn."""

    worlds: EnvParams  # stacked, leading axis [N]
    log_weight: jax.Array  # f32[N]: log-probability of each world per episode
    is_town: jax.Array  # bool[N]: the world is a town stretch
    root: jax.Array  # key data u32[2]: training_root(seed), episodes' keys derive from it

    @property
    def sim(self) -> SimConfig:
        return self.worlds.sim

    @property
    def obs(self):
        return self.worlds.obs

    @property
    def reward(self):
        return self.worlds.reward

    @property
    def scene(self):
        return self.worlds.scene

    def world(self, index) -> EnvParams:
        """The EnvParams of world `index` (i32[])."""
        return jax.tree.map(lambda x: x[index], self.worlds)


@struct.dataclass
class MixedState:
    """A :class:`MixedWorldEnv` state: the wrapped env's and the world its episode is in."""

    inner: Any  # the wrapped env's state (train.shaping.TrainingState)
    world: jax.Array  # i32[]: index into the pool


class MixedWorldEnv:
    """The wrapped env in a world drawn from the pool at every reset (gymnax interface, with
    auto-reset and ``info["final_observation"]`` as the wrapped env's). `env` must be a
    :class:`train.shaping.TrainingEnv` (its ``play`` runs a decision without resetting)."""

    def __init__(self, env):
        if not hasattr(env, "play"):
            raise ValueError(f"env: MixedWorldEnv wraps a train.shaping.TrainingEnv "
                             f"(got {type(env).__name__})")
        self._env = env

    def __eq__(self, other):
        return isinstance(other, MixedWorldEnv) and self._env == other._env

    def __hash__(self):
        return hash(("mixed", self._env))

    @property
    def num_actions(self) -> int:
        return self._env.num_actions

    def episode_key(self, key, pool: WorldPool):
        """(world i32[], key of the episode's reset): the world drawn from `key` and a key
        derived from the pool's training root (see the module docstring)."""
        k_world, k_episode = jax.random.split(key)
        world = jax.random.categorical(k_world, pool.log_weight).astype(jnp.int32)
        bits = jax.random.bits(k_episode, (), jnp.uint32)
        return world, jax.random.fold_in(jax.random.wrap_key_data(pool.root), bits)

    def reset(self, key, pool: WorldPool):
        world, k = self.episode_key(key, pool)
        obs, inner = self._env.reset(k, pool.world(world))
        return obs, MixedState(inner=inner, world=world)

    def world_params(self, state: MixedState, pool: WorldPool) -> EnvParams:
        """The EnvParams of the world `state`'s episode is in."""
        return pool.world(state.world)

    def step(self, key, state: MixedState, action, pool: WorldPool):
        """One decision in the state's world; an ended episode restarts in a new draw."""
        before = state.world
        params = pool.world(before)
        inner, reward, term, trunc, info, final_obs = self._env.play(state.inner, action, params)
        done = term | trunc
        obs_re, state_re = self.reset(key, pool)
        state = jax.tree.map(lambda a, b: jnp.where(done, a, b), state_re,
                             MixedState(inner=inner, world=state.world))
        obs = jax.tree.map(lambda a, b: jnp.where(done, a, b), obs_re, final_obs)
        info = dict(info)
        info["final_observation"] = final_obs
        info["town"] = pool.is_town[before]  # the episode of this step was in the town
        return obs, state, reward.astype(jnp.float32), term, trunc, info


# ---------------------------------------------------------------------------------------------
# The pool
# ---------------------------------------------------------------------------------------------

def polyline_stretch(points: np.ndarray, start_m: float, length_m: float) -> np.ndarray:
    """The part of a polyline f[N, 2] from arc length `start_m` to `start_m + length_m`
    (clipped to the polyline), its own vertices in between kept: f64[M, 2] metres."""
    p = np.asarray(points, np.float64)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    a, b = max(0.0, start_m), min(cum[-1], start_m + length_m)
    if not b > a:
        raise ValueError(f"start_m: {start_m!r} leaves nothing of a {cum[-1]:.1f} m path")

    def at(s):
        i = min(int(np.searchsorted(cum, s, side="right")) - 1, len(p) - 2)
        t = (s - cum[i]) / max(cum[i + 1] - cum[i], 1e-12)
        return p[i] + t * (p[i + 1] - p[i])

    inner = [p[i] for i in range(len(p)) if a < cum[i] < b]
    return np.stack([at(a), *inner, at(b)])


def town_stretch_params(world, town: Town, sim: SimConfig, obs, path_i: int, day_i: int,
                        time_i: int, start_m: float, length_m: float, reward) -> EnvParams:
    """EnvParams of a stretch of town path `path_i` (metres `start_m` to `start_m +
    length_m`) at day `day_i` and time `time_i`: the traversal's crowd and carriageways, the
    car starting at rest at the stretch's start, the episode ``horizon_factor`` x the
    stretch's free-flow time at the rule driver's cruise speed."""
    from crowdsim.scenarios import _scene_of

    waypoints = polyline_stretch(town.paths[path_i].waypoints, start_m, length_m)
    length = polyline_length(waypoints)
    n_route = int(math.ceil(length / veh_lib.ROUTE_SPACING_M)) + 2
    route = veh_lib.build_route(waypoints, n_route, sim.vehicle)
    scene = _scene_of(world, path_i, day_i, time_i).replace(route=route)
    seconds = math.ceil(sim.horizon_factor * length / sim.rule_driver.cruise_speed)
    i32 = lambda x: device_array(x, np.int32)  # noqa: E731
    return EnvParams(scene=scene,
                     waypoints=device_array(resample_n(waypoints, N_WAYPOINTS), np.float32),
                     max_steps_in_episode=i32(seconds * sim.fps), path_i=i32(path_i),
                     day_i=i32(day_i), time_i=i32(time_i), reward=reward, sim=sim, obs=obs)


MIN_FIRST_LEG_M = 3.0  # a stretch never starts closer than this before a corner


def draw_town_worlds(town: Town, n: int, stretch_m: float, rng: np.random.Generator):
    """n (path_i, day_i, time_i, start_m) drawn uniformly: a traversal of the experiment's
    grid (every path x day x time alike) and a start along its path leaving `stretch_m`.

    A start less than ``MIN_FIRST_LEG_M`` before a corner moves back to that distance (or to
    the path's start): the car starts on a straight, heading along its lane."""
    out = []
    for _ in range(n):
        p_i = int(rng.integers(len(town.paths)))
        d_i, t_i = int(rng.integers(len(DAYS))), int(rng.integers(len(TIMES)))
        points = town.paths[p_i].waypoints
        room = max(town.paths[p_i].length_m - stretch_m, 0.0)
        start = float(rng.uniform(0.0, room))
        cum = np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))
        corner = cum[np.searchsorted(cum, start, side="right")] if start < cum[-1] else cum[-1]
        if corner - start < MIN_FIRST_LEG_M:
            start = max(0.0, float(corner) - MIN_FIRST_LEG_M)
        out.append((p_i, d_i, t_i, start))
    return out


def world_pool(base: EnvParams, *, town_fraction: float, n_town: int, stretch_m: float,
               seed: int, town: Town | None = None, demand=None) -> WorldPool:
    """The pool of `base` (the training scenario, drawn with probability 1 - town_fraction)
    and `n_town` town stretches of `stretch_m` metres sharing `town_fraction`, drawn with a
    NumPy generator seeded by `seed` (deterministic)."""
    if not 0.0 < town_fraction <= 1.0:
        raise ValueError(f"town_fraction: must be in (0, 1] for a pool (got {town_fraction!r})")
    town = town or load_town()
    demand = demand or load_demand()
    world = build_world(town, demand, base.sim)
    rng = np.random.default_rng([seed, TRAINING_KEY_TAG])
    towns = [town_stretch_params(world, town, base.sim, base.obs, *draw, stretch_m,
                                 base.reward)
             for draw in draw_town_worlds(town, n_town, stretch_m, rng)]
    weights = np.array([1.0 - town_fraction] + [town_fraction / n_town] * n_town)
    with np.errstate(divide="ignore"):
        log_w = np.log(weights).astype(np.float32)
    return WorldPool(worlds=stack([base] + towns), log_weight=jnp.asarray(log_w),
                     is_town=jnp.asarray([False] + [True] * n_town),
                     root=jax.random.key_data(training_root(seed)))
