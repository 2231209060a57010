"""Compact observations: what the pedestrians write into the grid, instead of the grid.

The ego grid of :mod:`crowdsim.observation` (f32[L, 40, 30], 8,400 values with L = 7) is a
constant, the ego footprint in layer 0 (:func:`crowdsim.observation.background`), overwritten
by at most one pedestrian per cell (:func:`crowdsim.observation.pedestrian_cells`) and, with
the path layer, by the car's path ahead. So a grid is given exactly by what its writers write:
a :class:`CompactObservation` keeps, for at most K pedestrians (``TrainConfig.compact_slots``),
the flat cell each writes and its values there, the ego speed, and how many writers did not
fit (``overflow``: the grid rebuilt by :func:`grid_of` is the env's exactly when it is 0).

K is capped at the pedestrian slots P of the env (50 at the intersections): a compact
observation of K >= P slots cannot overflow. When more than K pedestrians write cells, the K
nearest the ego's centre are kept (ties: the lower slot), so the result is deterministic and
what is dropped is what is farthest away.

Bytes per observation with L = 7 pedestrian layers, values float16 and K slots:
``2 K`` (cells, int16) + ``2 L K`` (values) + 4 (speed) + 4 (overflow) = 16 K + 8, i.e.
1,032 at K = 64 and 808 at K = 50, against 16,800 of a float16 grid (+ 82 with the path
layer: its ``PATH_POINTS`` cells, int16).

In the trainer (``TrainConfig.replay_obs = "compact"``) the env's observations are compact
(:func:`compact_env`); the network still sees grids: ``grid_of`` rebuilds them, batched, for
acting (values float32: the env's grid exactly) and inside the update (values as stored).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from crowdsim.observation import ObsConfig, Observation, background, observe_cells


@struct.dataclass
class CompactObservation:
    """What at most K pedestrians (and the path) write into one ego grid (leading batch axes
    on every field when batched)."""

    cell: jax.Array  # i16[K]: flat cell row * n_cols + col; n_rows * n_cols: writes nothing
    values: jax.Array  # f32[Lp, K] (f16 as stored): their layer values; 0 where no write
    speed: jax.Array  # f32[]: the ego speed, m/s
    overflow: jax.Array  # i32[]: pedestrians that wrote a cell but did not fit in K (dropped)
    path_cell: Any = None  # i16[PATH_POINTS] with ObsConfig.path (the path's cells), else None


def cell_dtype(config: ObsConfig):
    """The narrowest signed integer holding every flat cell and the sentinel n_rows * n_cols."""
    return jnp.int16 if config.n_rows * config.n_cols < 2**15 else jnp.int32


def slots_of(k: int, n_pedestrians: int) -> int:
    """The slots a compact observation keeps: K, capped at the P pedestrian slots (with
    K >= P nothing can overflow)."""
    if not (isinstance(k, int) and k >= 1):
        raise ValueError(f"compact_slots: must be a positive integer (got {k!r})")
    return min(k, n_pedestrians)


def nearest_first(cell, config: ObsConfig):
    """i32[P]: an order of the P pedestrian slots, those that write a cell first, nearest the
    ego's centre first (squared distance of cell centres, exact in integers), ties by slot.

    cell i32[P]: flat cells, ``n_rows * n_cols`` for none (:func:`pedestrian_cells`)."""
    n_cells = config.n_rows * config.n_cols
    ego_row, ego_col = config.ego_cell  # the ego's centre is that cell's front-left corner
    row, col = cell // config.n_cols, cell % config.n_cols
    # Twice the offset of the cell centre from the ego's centre, in cells: odd integers.
    d_row, d_col = 2 * (ego_row - row) - 1, 2 * (ego_col - col) - 1
    dist = jnp.where(cell < n_cells, d_row * d_row + d_col * d_col, jnp.iinfo(jnp.int32).max)
    return jnp.argsort(dist, stable=True).astype(jnp.int32)


def compact_of_cells(cell, values, speed, config: ObsConfig, k: int,
                     path_cell=None) -> CompactObservation:
    """The :class:`CompactObservation` of what P pedestrians write (cell i32[P], values
    f32[Lp, P] of :func:`crowdsim.observation.pedestrian_cells`; speed f32[] m/s;
    path_cell i32[PATH_POINTS] or None), keeping ``slots_of(k, P)`` slots."""
    n_cells = config.n_rows * config.n_cols
    slots = slots_of(k, cell.shape[0])
    keep = nearest_first(cell, config)[:slots]
    kept = cell[keep]
    writes = kept < n_cells
    n_writers = jnp.sum(cell < n_cells, dtype=jnp.int32)
    dtype = cell_dtype(config)
    return CompactObservation(
        cell=kept.astype(dtype),
        values=jnp.where(writes[None, :], values[:, keep], 0.0).astype(jnp.float32),
        speed=jnp.asarray(speed, jnp.float32),
        overflow=n_writers - jnp.sum(writes, dtype=jnp.int32),
        path_cell=None if path_cell is None else path_cell.astype(dtype),
    )


def compact_observation(car, peds, config: ObsConfig, k: int,
                        route=None) -> CompactObservation:
    """The compact form of :func:`crowdsim.observation.observe` of a
    :class:`~crowdsim.vehicle.Vehicle` among :class:`~crowdsim.pedestrians.Pedestrians`
    (P slots), keeping at most `k` writing pedestrians (the nearest); `route` (the car's
    :class:`~crowdsim.vehicle.Route`) is needed with the path layer."""
    cell, values, path_cell = observe_cells(car, peds, config, route)
    return compact_of_cells(cell, values, car.speed, config, k, path_cell)


def _grid_of_one(compact: CompactObservation, config: ObsConfig, base) -> Observation:
    n_ped = config.n_pedestrian_layers
    grid = jnp.asarray(base, compact.values.dtype)
    grid = grid.at[:n_ped, compact.cell.astype(jnp.int32)].set(compact.values, mode="drop")
    if config.path:
        grid = grid.at[n_ped, compact.path_cell.astype(jnp.int32)].set(1.0, mode="drop")
    return Observation(grid=grid.reshape(config.shape), speed=compact.speed)


def grid_of(compact: CompactObservation, config: ObsConfig,
            footprint: np.ndarray) -> Observation:
    """The grid :class:`~crowdsim.observation.Observation` a compact one stands for (any
    leading batch axes; the grid in the dtype of ``compact.values``).

    footprint bool[rows, cols]: :func:`crowdsim.observation.footprint_mask`. Where nothing
    overflowed it equals the env's observation, exactly for float32 values and as the env's
    grid cast to float16 for float16 values (what a float16 grid store holds)."""
    fn = lambda c: _grid_of_one(c, config, background(config, footprint))  # noqa: E731
    for _ in range(compact.cell.ndim - 1):
        fn = jax.vmap(fn)
    return fn(compact)


def stored(obs, dtype):
    """A compact observation with its values cast to the replay's storage `dtype`."""
    return obs.replace(values=obs.values.astype(dtype))


@dataclass(frozen=True)
class CompactObserver:
    """``observe(env_state, params) -> CompactObservation`` of a crowdsim env state (for
    :class:`train.shaping.TrainingEnv`'s ``observe``); hashable, so equal observers give
    equal envs."""

    slots: int

    def __call__(self, state, params) -> CompactObservation:
        route = params.route if params.obs.path else None
        return compact_observation(state.car, state.peds, params.obs, self.slots, route)


def compact_env(env, slots: int):
    """`env` with compact observations of `slots` slots, the original left as it is: a copy
    of a :class:`train.shaping.TrainingEnv` with its ``observe`` replaced; a copy of a wrapper
    of one (a :class:`train.worlds.MixedWorldEnv`) around such a copy; a crowdsim env wrapped
    in a TrainingEnv (its own reward, one frame per decision)."""
    from train.shaping import TrainingEnv

    if isinstance(env, TrainingEnv):
        out = copy.copy(env)
        out.observe = CompactObserver(slots)
        return out
    if "_env" in vars(env):  # a wrapper of a TrainingEnv
        out = copy.copy(env)
        out._env = compact_env(env._env, slots)
        return out
    if not hasattr(env, "_transition"):
        raise ValueError("replay_obs: 'compact' needs a crowdsim env (the pedestrians' cells "
                         f"are read from its state; got {type(env).__name__})")
    return compact_env(TrainingEnv(env, 1, "env"), slots)
