"""The Monte Carlo engine: thousands of traversals, each a `lax.scan` over frames, vmapped.

A traversal is a (path, day, time) triple. For every traversal and Monte Carlo run the engine
draws the pedestrians of each landmark from the demand profile, spawns them, and drives the car
along the path with a driver until it arrives (or a horizon of a few times the free-flow travel
time passes: such runs are flagged ``stalled``). Once per whole second it samples how many
pedestrians are within ``near_radius_m`` of the car, and whether that second is a near-miss
second (the car's front would reach some walker within ``near_miss_ttc_s``, :mod:`crowdsim.ttc`);
collisions and the closest approach are reduced inside the loop, so no
per-frame history is kept.

Only landmarks whose pedestrians can come within ``relevance_margin_m`` of a path are simulated
for it (pedestrians never leave the disc that holds their landmark's spawn points), which changes
no result but saves the work on pedestrians that cannot matter.
"""

from __future__ import annotations

import functools
import math
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from crowdsim import pedestrians as ped_lib
from crowdsim import ttc as ttc_lib
from crowdsim import vehicle as veh_lib
from crowdsim import world as world_lib
from crowdsim.arrays import device_array
from crowdsim.demand import DAYS, TIMES, Demand, day_index, load_demand, time_index
from crowdsim.driver import Driver, DriverInput, RuleDriverParams, make_rule_based_driver
from crowdsim.geometry import point_polyline_distance
from crowdsim.town import Town, TownError
from crowdsim.world import (
    DEMAND,
    Scene,
    TurnSweep,
    roads_by_group,
    route_fillets,
    segment_road,
    spawn,
)


@dataclass(frozen=True)
class SimConfig:
    """Simulation settings (seconds, metres, m/s). Defaults follow the paper."""

    fps: int = 15
    near_radius_m: float = 20.0  # the paper counts pedestrians within 20 m
    horizon_factor: float = 3.0  # horizon = this x the longest free-flow travel time
    relevance_margin_m: float = 40.0  # > near radius and the driver's look-ahead
    near_miss_ttc_s: float = 1.5  # s: a near-miss second has a walker TTC below this
    walkers: ped_lib.WalkerParams = field(default_factory=ped_lib.WalkerParams)
    vehicle: veh_lib.VehicleParams = field(default_factory=veh_lib.VehicleParams)
    rule_driver: RuleDriverParams = field(default_factory=RuleDriverParams)

    def __post_init__(self):
        checks = {
            "fps": self.fps >= 1,
            "near_radius_m": self.near_radius_m > 0,
            "horizon_factor": self.horizon_factor >= 1.0,
            "relevance_margin_m": self.relevance_margin_m >= self.near_radius_m,
            "near_miss_ttc_s": isinstance(self.near_miss_ttc_s, (int, float))
            and not isinstance(self.near_miss_ttc_s, bool)
            and math.isfinite(self.near_miss_ttc_s) and self.near_miss_ttc_s > 0,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"SimConfig.{name}: invalid value {getattr(self, name)!r}")


@dataclass(frozen=True)
class TraversalGrid:
    """The traversals to simulate: index arrays i32[T] into the town's paths, DAYS and TIMES."""

    path_idx: np.ndarray
    day_idx: np.ndarray
    time_idx: np.ndarray
    path_names: tuple[str, ...]
    path_length_m: tuple[float, ...] = ()  # each path's length (town.path(name).length_m)

    def __len__(self) -> int:
        return len(self.path_idx)

    def label(self, t: int) -> str:
        """'A Mon 07:00' for traversal t."""
        p, d, h = self.path_idx[t], self.day_idx[t], self.time_idx[t]
        return f"{self.path_names[p]} {DAYS[d]} {TIMES[h]}"

    def index(self, path: str, day: str, time: str) -> int:
        """The index t of traversal (path, day, time) in this grid; ValueError if absent."""
        p = self.path_names.index(path) if path in self.path_names else -1
        hit = np.flatnonzero((self.path_idx == p) & (self.day_idx == day_index(day))
                             & (self.time_idx == time_index(time)))
        if len(hit) == 0:
            raise ValueError(f"traversal: {path} {day} {time} is not in this grid")
        return int(hit[0])


def traversal_grid(town: Town, paths=None, days=None, times=None) -> TraversalGrid:
    """All (path, day, time) combinations, path-major then day then time (147 by default)."""
    names = town.path_names
    paths = names if paths is None else paths
    p_idx = []
    for p in paths:
        if p not in names:
            raise TownError(f"path: unknown path {p!r}; this town has {list(names)}")
        p_idx.append(names.index(p))
    d_idx = [day_index(d) for d in (DAYS if days is None else days)]
    t_idx = [time_index(t) for t in (TIMES if times is None else times)]
    mesh = np.array([(p, d, t) for p in p_idx for d in d_idx for t in t_idx], dtype=np.int32)
    lengths = tuple(float(town.path(n).length_m) for n in names)
    return TraversalGrid(mesh[:, 0], mesh[:, 1], mesh[:, 2], names, lengths)


@struct.dataclass
class World:
    """Device arrays of a town and its demand, shared by every run."""

    routes: veh_lib.Route  # stacked over paths: xy f32[NP, W, 2], ...
    slot_group: jax.Array  # i32[NP, P]: landmark of each pedestrian slot, -1 for padding
    points: jax.Array  # f32[L, K, 2]: spawn/destination points per landmark, padded
    n_points: jax.Array  # i32[L]
    presence: jax.Array  # f32[L, 7, 7]: P(visitor present) per landmark, day, time
    roads: jax.Array  # f32[L, R, 6]: the carriageways of each landmark (world.roads_by_group)

    def scene(self, path_i, day_i=0, time_i=0) -> Scene:
        """The :class:`crowdsim.world.Scene` of traversal (path, day, time): its route, the
        pedestrians of the landmarks relevant to the path, present by the demand profile (only
        the spawn reads the presence: a frame step needs the path alone)."""
        slot = self.slot_group[path_i]
        presence = self.presence[jnp.maximum(slot, 0), day_i, time_i]
        n_groups = self.points.shape[0]
        return Scene(
            route=jax.tree.map(lambda x: x[path_i], self.routes),
            roads=self.roads,
            points=self.points,
            n_points=self.n_points,
            n_spawn_points=self.n_points,  # town landmarks have no exits
            spawn_mode=jnp.int32(DEMAND),
            group_weight=jnp.full(n_groups, 1.0 / n_groups, jnp.float32),
            slot_group=slot,
            slot_presence=jnp.where(slot >= 0, presence, 0.0).astype(jnp.float32),
            slot_arrival_step=jnp.zeros(slot.shape, jnp.int32),
            n_initial_min=jnp.int32(0),
            n_initial_max=jnp.int32(0),
        )


@dataclass(frozen=True)
class TraversalResult:
    """Per-run outcomes of :func:`simulate_traversals` (NumPy arrays, T traversals x R runs)."""

    near_counts: np.ndarray  # i32[T, R, S]: pedestrians within near_radius_m at each second
    valid: np.ndarray  # bool[T, R, S]: that second lies within the traversal
    collisions: np.ndarray  # i32[T, R]: pedestrians that started touching the car
    duration_s: np.ndarray  # f32[T, R]: time to reach the end (horizon if stalled)
    stalled: np.ndarray  # bool[T, R]: did not reach the end within the horizon
    min_gap_m: np.ndarray  # f32[T, R]: closest approach of a pedestrian to the car body
    max_speed: np.ndarray  # f32[T, R]: m/s
    n_pedestrians: np.ndarray  # i32[T, R]: pedestrians simulated (relevant landmarks only)
    # i32[T, R]: seconds sampled with some walker's time to collision under near_miss_ttc_s
    near_miss_s: np.ndarray
    grid: TraversalGrid
    fps: int
    near_miss_ttc_s: float = SimConfig.near_miss_ttc_s  # s: the threshold of near_miss_s

    @property
    def pedestrian_steps(self) -> int:
        """Active-pedestrian frames of unfinished traversals: the work actually simulated."""
        frames = np.round(self.duration_s * self.fps).astype(np.int64)
        return int(np.sum(frames * self.n_pedestrians))


def relevant_landmarks(town: Town, path_name: str, margin_m: float) -> list[int]:
    """Indices of landmarks whose pedestrians can come within `margin_m` of the path."""
    wp = town.path(path_name).waypoints
    keep = []
    for i, lm in enumerate(town.landmarks):
        centre = lm.spawn_points.mean(axis=0)
        reach = float(np.max(np.linalg.norm(lm.spawn_points - centre, axis=1)))
        gap = float(point_polyline_distance(centre[None], wp)[0]) - reach
        if gap <= margin_m and lm.max_pedestrians > 0:
            keep.append(i)
    return keep


def build_world(town: Town, demand: Demand, config: SimConfig) -> World:
    """Pack a town and its demand into padded device arrays."""
    n_route = max(int(math.ceil(p.length_m / veh_lib.ROUTE_SPACING_M)) + 1 for p in town.paths)
    routes = [veh_lib.build_route(p.waypoints, n_route, config.vehicle) for p in town.paths]
    stacked = jax.tree.map(lambda *xs: device_array(np.stack(xs)), *routes)
    slots = []
    for p in town.paths:
        groups = []
        for i in relevant_landmarks(town, p.name, config.relevance_margin_m):
            groups += [i] * town.landmarks[i].max_pedestrians
        slots.append(groups)
    n_slots = max(1, max(len(s) for s in slots))
    slot_group = np.full((len(slots), n_slots), -1, np.int32)
    for i, s in enumerate(slots):
        slot_group[i, : len(s)] = s
    k = max(len(lm.spawn_points) for lm in town.landmarks)
    points = np.zeros((len(town.landmarks), k, 2), np.float32)
    n_points = np.zeros(len(town.landmarks), np.int32)
    for i, lm in enumerate(town.landmarks):
        points[i, : len(lm.spawn_points)] = lm.spawn_points
        n_points[i] = len(lm.spawn_points)
    return World(
        routes=stacked,
        slot_group=device_array(slot_group),
        points=device_array(points),
        n_points=device_array(n_points),
        presence=device_array(demand.presence_probability(town), np.float32),
        roads=device_array(roads_by_group(points, n_points, town_roads(town))),
    )


# How far past the kerbs the car's body goes in the town's right-angle turns (metres, no
# margin; see crowdsim.world.TurnSweep): the most of the sizing run of
# tests/crowdsim/test_carriageway.py (`python -m tests.crowdsim.test_carriageway`) along paths
# A, B and C: steady speeds 0.25-15 m/s every 0.25 m/s, 32 random speed schedules, each throttle
# action held, the rule driver. The paths' corners are sharp: the body cuts a right turn's
# inner corner up to 2.43 m deep along the bisector (at top speed), and after a left turn
# swings out past the exit's kerb by up to 1.16 m at a creep (short look-ahead) and 0.75 m at
# speed, up to 26 m past the corner.
TOWN_TURN_SWEEP = TurnSweep(
    right_cut_m=2.43, right_kerb_out_m=0.80, right_kerb_along_m=4.14,
    left_runout=((0.84, 6.39, 1.16), (0.84, 25.91, 0.75)),
)


def town_roads(town: Town) -> np.ndarray:
    """f32[R, 6]: the town's carriageway, the walkers' and the renderer's: first the rectangle
    of every road (two lanes of town.lane_width_m, in town.roads order), then the fillets of
    the paths' turns (:func:`crowdsim.world.route_fillets` of :data:`TOWN_TURN_SWEEP`, plus
    ``FILLET_MARGIN_M`` = 0.15 m), so that the car's body is on it wherever it drives.

    The sidewalks run 1-3 m past the kerbs. A left turn's long run-out (0.90 m wide) and the
    kerb strips of a right turn's cut (0.95 m) stay off them. The short wide run-out (1.31 m,
    for 5.9 m) lies 0.31 m on the sidewalk, and the cut across a right turn's inner corner
    (2.58 m deep along the bisector; the square where the two sidewalks meet begins 1.41 m deep)
    covers a 1.65 m x 1.65 m triangle of that square: the car drives there at speed. The point
    where the sidewalks' centre lines meet (a mall's spawn point at one corner) stays 0.25 m
    clear of the cut.
    """
    rows = [segment_road(a, b, town.lane_width_m) for a, b in town.roads]
    rows += list(route_fillets([p.waypoints for p in town.paths], town.lane_width_m,
                               TOWN_TURN_SWEEP))
    return np.stack(rows) if rows else np.zeros((0, 6), np.float32)


def horizon_seconds(town: Town, config: SimConfig) -> int:
    """Seconds simulated at most: horizon_factor x the longest free-flow travel time."""
    longest = max(p.length_m for p in town.paths)
    return int(math.ceil(config.horizon_factor * longest / config.rule_driver.cruise_speed))


@struct.dataclass
class _Carry:
    car: veh_lib.Vehicle
    peds: ped_lib.Pedestrians
    touching: jax.Array  # bool[P]
    collisions: jax.Array  # i32[]
    frames: jax.Array  # i32[] frames driven before arrival
    min_gap: jax.Array  # f32[]
    max_speed: jax.Array  # f32[]


def init_run(key, path_i, day_i, time_i, world: World):
    """Draw one Monte Carlo run: (car, pedestrians, scene) for traversal (path, day, time)."""
    scene = world.scene(path_i, day_i, time_i)
    car, peds = spawn(key, scene)
    return car, peds, scene


def start_carry(car: veh_lib.Vehicle, peds: ped_lib.Pedestrians) -> _Carry:
    """The per-frame state of a run that has not started: nothing touched, nothing driven."""
    return _Carry(
        car=car,
        peds=peds,
        touching=jnp.zeros(peds.active.shape, bool),
        collisions=jnp.int32(0),
        frames=jnp.int32(0),
        min_gap=jnp.float32(jnp.inf),
        max_speed=jnp.float32(0.0),
    )


def frames_per_decision(driver: Driver, config: SimConfig) -> int:
    """How many frames the driver holds each action: its ``frames_per_decision`` attribute
    (a learned controller's decision interval), 1 (every frame) when it has none. Must divide
    the frame rate, so decisions fall on the same frames of every second."""
    k = int(getattr(driver, "frames_per_decision", 1))
    if k < 1 or config.fps % k:
        raise ValueError(
            f"driver.frames_per_decision: must divide fps = {config.fps} (got {k!r})"
        )
    return k


def frame_step(carry: _Carry, scene: Scene, driver: Driver, config: SimConfig) -> _Carry:
    """One frame: the driver acts, car and pedestrians move, contacts are counted."""
    action = driver(DriverInput(car=carry.car, route=scene.route, peds=carry.peds))
    return frame_step_with_action(carry, action, scene, config)


def frame_step_with_action(carry: _Carry, action, scene: Scene, config: SimConfig) -> _Carry:
    """One frame with a given action (i32[]): :func:`crowdsim.world.frame_step`, then the
    run's contacts (pedestrians that start touching the car), closest gap and top speed."""
    driving = ~carry.car.arrived
    car, peds, gap = world_lib.frame_step(
        carry.car, carry.peds, carry.frames, action, scene, config
    )
    touching = (gap <= 0.0) & driving
    new_contacts = jnp.sum(touching & ~carry.touching, dtype=jnp.int32)
    return _Carry(
        car=car,
        peds=peds,
        touching=touching,
        collisions=carry.collisions + new_contacts,
        frames=carry.frames + driving.astype(jnp.int32),
        min_gap=jnp.where(driving, jnp.minimum(carry.min_gap, jnp.min(gap)), carry.min_gap),
        max_speed=jnp.where(driving, jnp.maximum(carry.max_speed, car.speed), carry.max_speed),
    )


def play_second(carry: _Carry, scene: Scene, driver: Driver, config: SimConfig) -> _Carry:
    """`config.fps` frames; the driver decides every `frames_per_decision(driver)` frames and
    its action is held in between."""
    return play_second_recorded(carry, scene, driver, config, lambda c: None)[0]


def play_second_recorded(carry: _Carry, scene: Scene, driver: Driver, config: SimConfig,
                         record: Callable[[_Carry], object]):
    """:func:`play_second`, also returning ``record(carry)`` after every frame, stacked along
    a leading axis of `config.fps` frames (nothing is stacked when `record` returns None)."""
    hold = frames_per_decision(driver, config)

    def held(c, action):  # `hold` frames with one action
        def frame(c2, _):
            c2 = frame_step_with_action(c2, action, scene, config)
            return c2, record(c2)

        return jax.lax.scan(frame, c, None, length=hold)

    def decision(c, _):
        return held(c, driver(DriverInput(car=c.car, route=scene.route, peds=c.peds)))

    carry, frames = jax.lax.scan(decision, carry, None, length=config.fps // hold)
    # [decisions, hold, ...] -> [fps, ...]
    return carry, jax.tree.map(lambda x: x.reshape((config.fps,) + x.shape[2:]), frames)


def compact(peds: ped_lib.Pedestrians, n_slots: int) -> ped_lib.Pedestrians:
    """Keep `n_slots` slots, active pedestrians first (none may be dropped: caller checks)."""
    order = jnp.argsort(~peds.active, stable=True)
    if n_slots > order.shape[0]:  # more slots than the path has: pad with inactive copies
        order = jnp.concatenate([order, jnp.full(n_slots - order.shape[0], order[-1])])
    order = order[:n_slots]
    kept = jax.tree.map(lambda x: x[order], peds)
    return kept.replace(active=kept.active & (jnp.arange(n_slots) < jnp.sum(peds.active)))


@struct.dataclass
class _Lane:
    """One run in flight: its state plus the per-second samples written so far."""

    carry: _Carry
    path_i: jax.Array  # i32[]
    sec: jax.Array  # i32[], whole seconds simulated so far
    near: jax.Array  # i32[S]
    valid: jax.Array  # bool[S]
    near_miss: jax.Array  # i32[]: near-miss seconds so far

    @property
    def live(self):
        """bool[]: still driving and within the horizon."""
        return ~self.carry.car.arrived & (self.sec < self.near.shape[-1])


def _init_lane(key, path_i, day_i, time_i, world: World, *, n_slots, n_seconds) -> _Lane:
    car, peds, _ = init_run(key, path_i, day_i, time_i, world)
    carry = start_carry(car, compact(peds, n_slots))
    return _Lane(
        carry=carry,
        path_i=jnp.asarray(path_i, jnp.int32),
        sec=jnp.int32(0),
        near=jnp.zeros(n_seconds, jnp.int32),
        valid=jnp.zeros(n_seconds, bool),
        near_miss=jnp.int32(0),
    )


def near_count(car: veh_lib.Vehicle, peds: ped_lib.Pedestrians, config: SimConfig):
    """i32[]: pedestrians in the scene within ``config.near_radius_m`` of the car centre."""
    d = peds.pos - car.pos
    inside = peds.active & (ped_lib.squared_norm(d) <= config.near_radius_m**2)
    return jnp.sum(inside, dtype=jnp.int32)


def near_miss_second(car: veh_lib.Vehicle, peds: ped_lib.Pedestrians, config: SimConfig):
    """bool[]: whether some pedestrian in the scene, not touching the car, would be touched by
    the car's front within ``config.near_miss_ttc_s`` seconds if both kept their velocities
    (:mod:`crowdsim.ttc`:
    the car's body moving at its speed along its yaw, each walker's disc of
    :data:`crowdsim.pedestrians.RADIUS_M` at :func:`crowdsim.pedestrians.velocity`, i.e. its
    speed toward its destination, zero while it waits)."""
    vp = config.vehicle
    car_vel = car.speed * jnp.stack([jnp.cos(car.yaw), jnp.sin(car.yaw)])
    ttc, driven_into = ttc_lib.front_conflicts(car.pos, car.yaw, car_vel, vp.length_m,
                                               vp.width_m, peds.pos, ped_lib.velocity(peds),
                                               ped_lib.RADIUS_M)
    return ttc_lib.near_miss(ttc, driven_into, peds.active, config.near_miss_ttc_s)


def advance_second(lane, world: World, driver: Driver, config: SimConfig):
    """Sample the pedestrians near the car at second `lane.sec` (and, where the lane counts
    them, whether it is a near-miss second), then simulate `fps` frames.

    `lane`: any struct with the fields carry, path_i, sec, near, valid of :class:`_Lane`, and
    optionally its near_miss (i32[], counted only where present); returned with those advanced
    by one second, whether or not it is still live.
    """
    carry = lane.carry
    scene = world.scene(lane.path_i)
    near = lane.near.at[lane.sec].set(near_count(carry.car, carry.peds, config), mode="drop")
    valid = lane.valid.at[lane.sec].set(True, mode="drop")
    counted = {}
    if hasattr(lane, "near_miss"):  # static: the struct's fields
        hit = near_miss_second(carry.car, carry.peds, config)
        counted["near_miss"] = lane.near_miss + hit.astype(jnp.int32)
    carry = play_second(carry, scene, driver, config)
    return lane.replace(carry=carry, sec=lane.sec + 1, near=near, valid=valid, **counted)


def _lane_second(lane: _Lane, world: World, *, driver, config) -> _Lane:
    """:func:`advance_second`, except that a lane that has arrived, or reached the horizon, is
    left exactly as it is."""
    new = advance_second(lane, world, driver, config)
    live = lane.live
    return jax.tree.map(lambda old, nw: jnp.where(live, nw, old), lane, new)


def _lane_outputs(lane: _Lane, config: SimConfig) -> dict:
    carry = lane.carry
    return {
        "near_counts": lane.near,
        "valid": lane.valid,
        "collisions": carry.collisions,
        "duration_s": carry.frames.astype(jnp.float32) / config.fps,
        "stalled": ~carry.car.arrived,
        "min_gap_m": carry.min_gap,
        "max_speed": carry.max_speed,
        "n_pedestrians": jnp.sum(carry.peds.active, dtype=jnp.int32),
        "near_miss_s": lane.near_miss,
    }


def simulate_one(key, path_i, day_i, time_i, world: World, *, driver, config, n_seconds, n_slots):
    """One Monte Carlo run on its own (a per-run while loop): the reference for the engine.

    Returns the per-run fields of :class:`TraversalResult` as a dict of arrays.
    """
    lane = _init_lane(key, path_i, day_i, time_i, world, n_slots=n_slots, n_seconds=n_seconds)
    lane = jax.lax.while_loop(
        lambda lane: lane.live,
        lambda lane: _lane_second(lane, world, driver=driver, config=config),
        lane,
    )
    return _lane_outputs(lane, config)


def _advance(lanes: _Lane, world: World, *, driver, config, keep_running):
    """Step a batch of lanes second by second until at most `keep_running` are still live."""
    step = jax.vmap(
        functools.partial(_lane_second, driver=driver, config=config), in_axes=(0, None)
    )
    return jax.lax.while_loop(
        lambda lanes: jnp.sum(lanes.live) > keep_running, lambda lanes: step(lanes, world), lanes
    )


def _active_count(key, path_i, day_i, time_i, world: World):
    _, peds, _ = init_run(key, path_i, day_i, time_i, world)
    return jnp.sum(peds.active, dtype=jnp.int32)


_RUN_AXES = (0, 0, 0, 0, None)
_count_active = jax.jit(jax.vmap(_active_count, in_axes=_RUN_AXES))


@functools.lru_cache(maxsize=32)
def _compiled_fill(n_seconds: int, n_slots: int):
    """jit: a batch of lanes with fresh runs (of the per-lane run arguments) where `take`
    (bool[N]) is set, and the lanes as they are elsewhere."""
    init = jax.vmap(
        functools.partial(_init_lane, n_slots=n_slots, n_seconds=n_seconds), in_axes=_RUN_AXES
    )

    def fill(lanes, take, keys, path_i, day_i, time_i, world):
        fresh = init(keys, path_i, day_i, time_i, world)
        return jax.tree.map(
            lambda new, old: jnp.where(take.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
            fresh, lanes,
        )

    return jax.jit(fill, donate_argnums=0)


def driver_parts(driver: Driver):
    """(structure, leaves): how the engine compiles `driver`. A driver that is a JAX pytree
    (e.g. ``train.driver.DqnDriver``, whose leaves are the network weights) is compiled once
    per structure (its treedef: the network, not the weights) and its leaves are arguments of
    the compiled program, so drivers that differ only in their weights share one compilation;
    any other driver (a plain function) is a constant of its program: (driver, [])."""
    leaves, treedef = jax.tree.flatten(driver)
    if len(leaves) == 1 and leaves[0] is driver:  # not a pytree: the callable is the leaf
        return driver, []
    return treedef, leaves


def rebuild_driver(structure, leaves) -> Driver:
    """The driver of :func:`driver_parts`' (structure, leaves)."""
    if isinstance(structure, jax.tree_util.PyTreeDef):
        return jax.tree.unflatten(structure, leaves)
    return structure


@functools.lru_cache(maxsize=32)
def _compiled_advance(structure, config, mesh=None):
    """jit: advance a batch of lanes until at most `keep_running` (i32[]) are still live, with
    the driver of :func:`driver_parts`' `structure` and the leaves given to each call.

    With a `mesh` (the run axis over several devices) each device advances its own share of
    the lanes in its own loops, until at most ``keep_running // devices`` of them are live:
    no device waits for another inside the program. (Partitioned as one program, every
    iteration of a loop whose trip count the lanes decide, the seconds and a decision's pages
    of pedestrians, would end in a reduction across the devices, and each device would run
    as many iterations as the slowest.) A lane's run does not depend on how many iterations
    its batch makes: a lane that is not live is left as it is.
    """

    def advance(lanes, world, leaves, keep_running):
        return _advance(lanes, world, driver=rebuild_driver(structure, leaves), config=config,
                        keep_running=keep_running)

    if mesh is None:
        return jax.jit(advance)
    n_devices = mesh.size

    def per_device(lanes, world, leaves, keep_running):
        return advance(lanes, world, leaves, keep_running // n_devices)

    return jit_per_device(per_device, mesh, (True, False, False, False))


def jit_per_device(fn, mesh, split: tuple[bool, ...]):
    """jit of `fn` with each device of `mesh` (one axis, "runs") running it on its own share
    of the arguments whose `split` entry is True (their leading axis, a multiple of the
    devices; the others are given whole to every device) and nothing shared between the
    devices: its outputs are the devices' shares along their leading axis. Loops inside
    `fn` run per device, so none waits for another (no cross-device check on their
    conditions)."""
    from jax.sharding import PartitionSpec

    specs = tuple(PartitionSpec("runs") if s else PartitionSpec() for s in split)
    return jax.jit(jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=PartitionSpec("runs"),
                                 check_vma=False))


def _retired_lanes(n_lanes: int, n_seconds: int, n_slots: int, world: World) -> _Lane:
    """`n_lanes` lanes (NumPy, on the host) that hold no run: all zeros, at the horizon, so
    none is live and a step leaves them as they are."""
    one = jax.eval_shape(
        functools.partial(_init_lane, n_slots=n_slots, n_seconds=n_seconds),
        jax.random.key(0), 0, 0, 0, world,
    )

    lanes = jax.tree.map(lambda x: np.zeros((n_lanes,) + x.shape, x.dtype), one)
    return lanes.replace(sec=np.full(n_lanes, n_seconds, np.int32))


@functools.partial(jax.jit, static_argnames="config")
def _outputs(lanes: _Lane, config: SimConfig) -> dict:
    return jax.vmap(lambda lane: _lane_outputs(lane, config))(lanes)


@jax.jit
def _take_lanes(lanes: _Lane, idx) -> _Lane:
    """The lanes at `idx` (i32[K]) of a batch, as one compiled gather per batch shape."""
    return jax.tree.map(lambda x: x[idx], lanes)


def _pad_slots(lanes: _Lane, n_slots: int) -> _Lane:
    """Pad the pedestrian axis of a batch of lanes (NumPy arrays, on the host) to `n_slots`
    with inactive slots."""
    extra = n_slots - lanes.carry.touching.shape[1]

    def pad(x):
        return np.pad(x, [(0, 0), (0, extra)] + [(0, 0)] * (x.ndim - 2))

    carry = lanes.carry.replace(
        peds=jax.tree.map(pad, lanes.carry.peds), touching=pad(lanes.carry.touching)
    )
    return lanes.replace(carry=carry)


SLOT_QUANTUM = 32


def slot_bucket(n_active: int) -> int:
    """Pedestrian slots for a chunk: n_active rounded up to a multiple of SLOT_QUANTUM.

    Few distinct sizes keep the number of compilations small; whole multiples of the SIMD width
    keep every slot on the same vectorised code path, so results do not depend on the bucket.
    """
    return SLOT_QUANTUM * max(1, -(-int(n_active) // SLOT_QUANTUM))


_warned_one_device = False


def _warn_if_one_cpu_device(devices) -> None:
    """Say once, when the runs would go to one CPU device of a machine with several cores, how
    to use them all (XLA runs one device's program on one core)."""
    global _warned_one_device
    cores = os.cpu_count() or 1
    if _warned_one_device or len(devices) > 1 or devices[0].platform != "cpu" or cores < 2:
        return
    _warned_one_device = True
    warnings.warn(
        f"crowdsim: the Monte Carlo runs go to 1 CPU device, i.e. 1 of this machine's {cores} "
        "cores. For one device per core (the runs then split over the cores), call "
        "crowdsim.use_all_cpu_cores() before JAX starts (before any JAX computation), or set "
        f"XLA_FLAGS=--xla_force_host_platform_device_count={cores}.",
        RuntimeWarning, stacklevel=4,
    )


def _run_sharding():
    """Sharding of the run axis over all local devices, or None with a single device."""
    devices = jax.local_devices()
    _warn_if_one_cpu_device(devices)
    if len(devices) < 2:
        return None
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    return NamedSharding(Mesh(np.array(devices), ("runs",)), PartitionSpec("runs"))


def use_all_cpu_cores() -> None:
    """Expose every CPU core as a JAX host device (call before JAX starts its backend, i.e.
    before the first JAX computation; importing jax or crowdsim is fine).

    XLA runs one program per device on one core; with the run axis sharded over one device per
    core, the Monte Carlo engine uses them all. Does nothing if XLA_FLAGS already sets it.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        n = os.cpu_count() or 1
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def run_key(key, traversal: int, run: int):
    """The key of run `run` of traversal `traversal` (its index in the simulated grid), as
    :func:`simulate_traversals` draws it from `key`: replay one run of a simulation with it."""
    return jax.random.fold_in(jax.random.fold_in(key, jnp.uint32(traversal)), jnp.uint32(run))


@jax.jit
def _run_keys(key, traversal, run):
    return jax.vmap(lambda t, r: run_key(key, t, r))(traversal, run)


def run_keys(key, traversal: np.ndarray, run: np.ndarray):
    """Per-run keys: fold_in(fold_in(key, traversal), run), independent of chunking. key[N]."""
    return _run_keys(key, np.asarray(traversal, np.uint32), np.asarray(run, np.uint32))


def _padded(idx: np.ndarray, size: int) -> np.ndarray:
    """`idx` padded to `size` entries by repeating its first one (results are sliced off)."""
    return np.concatenate([idx, np.full(size - len(idx), idx[0])]) if len(idx) < size else idx


def simulate_traversals(
    key,
    town: Town,
    grid: TraversalGrid,
    n_runs: int = 100,
    *,
    demand: Demand | None = None,
    config: SimConfig | None = None,
    driver: Driver | None = None,
    first_run: int = 0,
    chunk_size: int = 1024,
    progress: Callable[[int, int], None] | None = None,
    traversal_ids=None,
) -> TraversalResult:
    """Simulate `n_runs` Monte Carlo runs of every traversal of `grid`.

    Runs are simulated in one batch of `chunk_size` lanes (bounded memory), a run entering
    a lane as soon as an earlier run has left it; each run's randomness comes from its
    (traversal, run) indices only, so results do not depend on the batch size nor on which
    runs shared a batch.
    `first_run` numbers the runs first_run .. first_run + n_runs - 1: they are the same runs
    (same keys, same crowds) as those of a longer simulation (crowdsim.distributed gives each
    process one range of runs).
    `traversal_ids` (int[T], default 0..T-1) are the traversal numbers that seed the runs: give
    a subset of a larger grid its indices in that grid and its runs are the very same runs
    (same crowds) as in the larger grid's simulation with the same key and driver.
    `progress(done_runs, total_runs)` is called after each chunk.
    `driver` (default: the rule driver of `config`) is compiled once per object, or, for a
    pytree driver, once per structure with its leaves as arguments (:func:`driver_parts`).
    """
    if not isinstance(n_runs, (int, np.integer)) or n_runs < 1:
        raise ValueError(f"n_runs: must be a positive integer (got {n_runs!r})")
    if not isinstance(first_run, (int, np.integer)) or first_run < 0:
        raise ValueError(f"first_run: must be a non-negative integer (got {first_run!r})")
    if not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"chunk_size: must be a positive integer (got {chunk_size!r})")
    if len(grid) == 0:
        raise ValueError("grid: holds no traversal")
    if grid.path_names != town.path_names:
        raise ValueError(f"grid: built for paths {grid.path_names}, town has {town.path_names}")
    ids = np.arange(len(grid)) if traversal_ids is None else np.asarray(traversal_ids)
    if ids.shape != (len(grid),) or not np.issubdtype(ids.dtype, np.integer) or (ids < 0).any():
        raise ValueError(
            f"traversal_ids: must be {len(grid)} non-negative integers, one per traversal "
            f"(got {traversal_ids!r})"
        )
    config = config or SimConfig()
    demand = demand or load_demand()
    driver = driver or make_rule_based_driver(config.rule_driver, config.vehicle)
    world = build_world(town, demand, config)
    n_seconds = horizon_seconds(town, config)

    t_of = np.repeat(np.arange(len(grid)), n_runs)
    r_of = np.tile(np.arange(first_run, first_run + n_runs), len(grid))
    total = len(t_of)
    # Runs are split over all local devices (several host CPU devices, or GPUs): each device
    # takes an equal share of every chunk. Whole multiples of the SIMD width per device keep
    # per-run results independent of the chunk size and of the number of devices.
    shard = _run_sharding()
    quantum = SLOT_QUANTUM * (1 if shard is None else shard.mesh.size)
    size = quantum * -(-min(chunk_size, total) // quantum)

    def place(x):
        return x if shard is None else jax.device_put(x, shard)

    def args(idx):
        t, r = t_of[idx], r_of[idx]
        return (
            place(run_keys(key, ids[t], r)),
            place(grid.path_idx[t]),  # NumPy in: nothing compiled to stage it
            place(grid.day_idx[t]),
            place(grid.time_idx[t]),
            world,
        )

    # Pass 1 (cheap): how many pedestrians each run draws. Runs then enter the batch in order
    # of crowd size, so the batch's pedestrian slots grow only as needed.
    n_active = np.zeros(total, np.int64)
    for lo in range(0, total, size):
        idx = np.arange(lo, min(lo + size, total))
        n_active[idx] = np.asarray(_count_active(*args(_padded(idx, size))))[: len(idx)]
    order = np.argsort(n_active, kind="stable")

    # One batch of `size` lanes runs in lockstep. Whenever `refill_at` of them have ended,
    # their results are stored and the next runs take their places, so few lanes idle while
    # the slowest run of a batch drives on. Once no run is left to start and only a few are
    # still driving, those are set aside and finish together in a narrower batch.
    refill_at = max(quantum, size // 16)
    keep_running = max(SLOT_QUANTUM, size // 16)
    structure, driver_leaves = driver_parts(driver)
    compiled = _compiled_advance(structure, config, None if shard is None else shard.mesh)

    def advance(lanes, world, keep_running):
        return compiled(lanes, world, driver_leaves, keep_running)

    parts: dict[str, np.ndarray] = {}
    holder = np.full(size, -1)  # the run each lane holds (-1: none)
    n_slots = slot_bucket(n_active[order[:size]].max())
    lanes = jax.tree.map(place, _retired_lanes(size, n_seconds, n_slots, world))

    def store(lanes):
        """Store the results of the lanes whose runs have ended, and free those lanes."""
        ended = np.flatnonzero((holder >= 0) & ~np.asarray(lanes.live))
        if len(ended):
            for name, value in _outputs(lanes, config).items():
                value = np.asarray(value)
                if name not in parts:
                    parts[name] = np.zeros((total,) + value.shape[1:], value.dtype)
                parts[name][holder[ended]] = value[ended]
            holder[ended] = -1

    started = 0
    while started < total:
        free = np.flatnonzero(holder < 0)[: total - started]
        runs = order[started : started + len(free)]
        need = slot_bucket(n_active[runs].max())
        if need > n_slots:  # a larger crowd than the batch has slots for: widen them
            lanes = jax.tree.map(place, _pad_slots(jax.device_get(lanes), need))
            n_slots = need
        per_lane = np.full(size, runs[0])
        per_lane[free] = runs
        take = np.zeros(size, bool)
        take[free] = True
        lanes = _compiled_fill(n_seconds, n_slots)(lanes, place(take), *args(per_lane))
        holder[free] = runs
        started += len(runs)
        target = size - refill_at if started < total else keep_running
        lanes = advance(lanes, world, np.int32(target))
        store(lanes)
        if progress is not None:
            progress(started - int(np.sum(holder >= 0)), total)
    live = np.flatnonzero(holder >= 0)
    if len(live):  # at most keep_running: one gather of those lanes, to the host
        width = quantum * -(-len(live) // quantum)
        lanes = jax.device_get(_take_lanes(lanes, _padded(live, width)))
        lanes = jax.tree.map(place, lanes)  # NumPy in: nothing compiled
        holder = np.concatenate([holder[live], np.full(width - len(live), -1)])
        store(advance(lanes, world, np.int32(0)))
        if progress is not None:
            progress(total, total)
    shape = (len(grid), n_runs)
    res = {k: v.reshape(shape + v.shape[1:]) for k, v in parts.items()}
    return TraversalResult(**res, grid=grid, fps=config.fps,
                           near_miss_ttc_s=config.near_miss_ttc_s)
