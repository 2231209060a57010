"""One world: the scene a run happens in, the spawn routine that draws its crowd, and the one
frame step (car, pedestrians, contacts) under the Monte Carlo engine and the env.

A :class:`Scene` is a pytree of arrays only, so scenes of different kinds (the 3-way and 4-way
intersections, town traversals of any path, day and time) pad to common shapes and stack along a
leading axis (:func:`pad_scene`, :func:`common_sizes`; :func:`crowdsim.scenarios.stack` does it
for env params); one vmapped batch can then hold all of them at once.

Crowds come in two spawn modes (``Scene.spawn_mode``):

- ``UNIFORM`` (intersections): the slots whose ``slot_arrival_step`` is 0 come first; a number
  drawn uniformly from [n_initial_min, n_initial_max] of them is present from the start, every
  later slot appears at its arrival frame; each slot joins a spawn group drawn by
  ``group_weight``.
- ``DEMAND`` (town): slot i belongs to ``slot_group[i]`` (-1: padding) and is present, from the
  start, with probability ``slot_presence[i]`` (the demand profile of the traversal's day and
  time).

A run's crowd is a function of its key only (one threefry draw, then an integer hash per slot),
the same function in the engine and in the env: for the same key, the env's town episode and the
engine's run are the same run.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from crowdsim import pedestrians as ped_lib
from crowdsim import vehicle as veh_lib

UNIFORM, DEMAND = 0, 1
NEVER = np.iinfo(np.int32).max  # arrival frame of a padding slot
EMPTY_ROAD = np.array([0.0, 0.0, 1.0, 0.0, -1.0, -1.0], np.float32)  # holds no point


@struct.dataclass
class Scene:
    """The world of one run: its path, carriageways, spawn groups and crowd (arrays only)."""

    route: veh_lib.Route  # the ego path resampled every metre, padded to W points
    # f32[G, R, 6]: the carriageways each group's pedestrians can reach (rectangles, see
    # pedestrians.on_carriageway; padded with empty ones): they walk straight between the
    # group's points, so never leave their hull (see :func:`roads_by_group`).
    roads: jax.Array
    points: jax.Array  # f32[G, K, 2] m: candidate spawn/destination points per group, padded
    n_points: jax.Array  # i32[G]: valid points of each group (destinations)
    # i32[G]: pedestrians appear at one of the first n_spawn_points points of their group; the
    # others are exits: a pedestrian that reaches one leaves the scene (town: no exits)
    n_spawn_points: jax.Array
    spawn_mode: jax.Array  # i32[]: UNIFORM or DEMAND
    group_weight: jax.Array  # f32[G]: P(a slot joins group g) (UNIFORM)
    slot_group: jax.Array  # i32[P]: group of each slot, -1 for padding (DEMAND)
    slot_presence: jax.Array  # f32[P]: P(slot present in a run) (DEMAND)
    slot_arrival_step: jax.Array  # i32[P]: frame at which a present slot appears (0: at start)
    n_initial_min: jax.Array  # i32[]: fewest pedestrians present at the start (UNIFORM)
    n_initial_max: jax.Array  # i32[]: most, inclusive (UNIFORM)

    @property
    def n_slots(self) -> int:
        """P, the padded number of pedestrian slots."""
        return int(self.slot_arrival_step.shape[-1])


def rectangle_road(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    """The carriageway row f32[6] of an axis-aligned rectangle (metres)."""
    return np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1), 1.0, 0.0,
                     0.5 * (x1 - x0), 0.5 * (y1 - y0)], np.float32)


def segment_road(a, b, half_width: float) -> np.ndarray:
    """The carriageway row f32[6] of a road along the centre-line segment a -> b, `half_width`
    each side, extended by `half_width` past both ends so that junctions are covered."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    length = float(np.linalg.norm(b - a))
    u = (b - a) / max(length, 1e-9)
    c = 0.5 * (a + b)
    return np.array([c[0], c[1], u[0], u[1], 0.5 * length + half_width, half_width], np.float32)


def _road_reaches_box(road: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Whether a carriageway row f32[6] may overlap the box [lo, hi] (x, y): no separating
    axis among the road's own two (a conservative test: it may say yes when they do not)."""
    c, u, half = road[0:2], road[2:4], road[4:6]
    v = np.array([-u[1], u[0]])
    corners = np.array([[x, y] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])]) - c
    for axis, h in ((u, half[0]), (v, half[1])):
        proj = corners @ axis
        if proj.min() > h or proj.max() < -h:
            return False
    return True


def roads_by_group(points: np.ndarray, n_points: np.ndarray, roads: np.ndarray) -> np.ndarray:
    """f32[G, R, 6]: for each group, the carriageways of `roads` f32[N, 6] that may overlap the
    bounding box of its points (f32[G, K, 2], the first n_points[g] valid), padded with empty
    rows to the largest count R (at least 1). A pedestrian never leaves its group's hull, so it
    is on a carriageway of `roads` exactly when it is on one of its group's: the frame step
    tests R rectangles per pedestrian instead of N."""
    points, n_points, roads = np.asarray(points), np.asarray(n_points), np.asarray(roads)
    keep = []
    for g in range(points.shape[0]):
        pts = points[g, : max(int(n_points[g]), 1)]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        keep.append([r for r in roads if _road_reaches_box(r, lo, hi)])
    width = max(1, max(len(k) for k in keep))
    out = np.tile(EMPTY_ROAD, (points.shape[0], width, 1))
    for g, rows in enumerate(keep):
        if rows:
            out[g, : len(rows)] = rows
    return out


def spawn(key, scene: Scene) -> tuple[veh_lib.Vehicle, ped_lib.Pedestrians]:
    """(car at the start of its route, pedestrians) of one run drawn from `key`."""
    seed = jax.random.bits(key, (2,), jnp.uint32)
    n_slots = scene.slot_arrival_step.shape[0]
    slot = jnp.arange(n_slots, dtype=jnp.uint32)
    initial = scene.slot_arrival_step == 0

    # UNIFORM: a number n0 of the initial slots, every later slot; groups by weight.
    span = (scene.n_initial_max - scene.n_initial_min + 1).astype(jnp.uint32)
    n0 = scene.n_initial_min + (ped_lib.hash_u32(seed[1]) % span).astype(jnp.int32)
    rank = jnp.cumsum(initial.astype(jnp.int32)) - 1  # among the initial slots
    present_u = (~initial | (rank < n0)) & (scene.slot_arrival_step < NEVER)
    cdf = jnp.cumsum(scene.group_weight)
    u = ped_lib.unit_float(ped_lib.slot_bits(seed, slot, 1))
    group_u = jnp.searchsorted(cdf, u * cdf[-1], side="right")
    group_u = jnp.minimum(group_u, scene.points.shape[0] - 1).astype(jnp.int32)
    # DEMAND: each slot of its landmark, with its presence probability.
    group_d = jnp.maximum(scene.slot_group, 0)
    u = ped_lib.unit_float(ped_lib.slot_bits(seed, slot, 2))
    present_d = (scene.slot_group >= 0) & (u < scene.slot_presence)

    demand = scene.spawn_mode == DEMAND
    peds = ped_lib.place(
        seed, slot,
        jnp.where(demand, group_d, group_u),
        jnp.where(demand, present_d, present_u),
        scene.slot_arrival_step,
        scene,
    )
    return veh_lib.start_on(scene.route), peds


def frame_step(car: veh_lib.Vehicle, peds: ped_lib.Pedestrians, frame, action, scene: Scene,
               config):
    """Advance one world by one frame: the car under `action`, then the walkers around it.

    car, peds: the state after `frame` frames (i32[]); action: i32[] index into
    :data:`crowdsim.vehicle.ACTION_THROTTLE`; config: a :class:`crowdsim.rollout.SimConfig`
    (fps, vehicle, walkers). Returns (car, peds, gap f32[P]): gap from each pedestrian's edge
    to the car body after the frame (inf for slots not in the scene); gap <= 0 is a contact.
    """
    dt = 1.0 / config.fps
    car = veh_lib.step(car, veh_lib.throttle_of(action), scene.route, config.vehicle, dt)
    peds, gap = ped_lib.step(peds, car, scene, config.vehicle, config.walkers, frame + 1, dt)
    return car, peds, gap


def _pad_to(x, shape, value):
    """Array x padded at the end of every axis to `shape` with `value`."""
    x = jnp.asarray(x)
    return jnp.pad(x, [(0, s - d) for s, d in zip(shape, x.shape)], constant_values=value)


def pad_scene(scene: Scene, *, n_route: int, n_roads: int, n_groups: int, n_group_points: int,
              n_slots: int) -> Scene:
    """The same world with its arrays padded to the given sizes (nothing added takes part):
    route points repeat the last one, roads hold nothing, groups have no points and no weight,
    slots never appear."""
    r = scene.route
    last = r.xy[-1]
    xy = jnp.concatenate([r.xy, jnp.broadcast_to(last, (n_route - r.xy.shape[0], 2))])
    adv = jnp.concatenate(
        [r.advisory_speed, jnp.broadcast_to(r.advisory_speed[-1], (n_route - r.xy.shape[0],))]
    )
    roads = jnp.concatenate(
        [scene.roads, jnp.broadcast_to(EMPTY_ROAD, scene.roads.shape[:1] + (
            n_roads - scene.roads.shape[1], 6))], axis=1)
    roads = jnp.concatenate(
        [roads, jnp.broadcast_to(EMPTY_ROAD, (n_groups - roads.shape[0], n_roads, 6))])
    return scene.replace(
        route=r.replace(xy=xy, advisory_speed=adv),
        roads=roads,
        points=_pad_to(scene.points, (n_groups, n_group_points, 2), 0.0),
        n_points=_pad_to(scene.n_points, (n_groups,), 0),
        n_spawn_points=_pad_to(scene.n_spawn_points, (n_groups,), 0),
        group_weight=_pad_to(scene.group_weight, (n_groups,), 0.0),
        slot_group=_pad_to(scene.slot_group, (n_slots,), -1),
        slot_presence=_pad_to(scene.slot_presence, (n_slots,), 0.0),
        slot_arrival_step=_pad_to(scene.slot_arrival_step, (n_slots,), NEVER),
    )


def common_sizes(scenes) -> dict:
    """The smallest sizes that every scene of `scenes` pads to (see :func:`pad_scene`)."""
    return {
        "n_route": max(s.route.xy.shape[0] for s in scenes),
        "n_roads": max(s.roads.shape[1] for s in scenes),
        "n_groups": max(s.points.shape[0] for s in scenes),
        "n_group_points": max(s.points.shape[1] for s in scenes),
        "n_slots": max(s.slot_arrival_step.shape[0] for s in scenes),
    }
