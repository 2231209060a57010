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

from dataclasses import dataclass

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


def _row(centre, direction, half_length: float, half_width: float) -> np.ndarray:
    """The carriageway row f32[6] of a rectangle: `centre` f[2] (metres), long axis along the
    unit vector `direction` f[2], half extents along and across it (metres)."""
    return np.array([centre[0], centre[1], direction[0], direction[1], half_length, half_width],
                    np.float32)


def segment_road(a, b, half_width: float) -> np.ndarray:
    """The carriageway row f32[6] of a road along the centre-line segment a -> b, `half_width`
    each side, extended by `half_width` past both ends so that junctions are covered."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    length = float(np.linalg.norm(b - a))
    u = (b - a) / max(length, 1e-9)
    return _row(0.5 * (a + b), u, 0.5 * length + half_width, half_width)


# Turn fillets: the carriageway a car's body sweeps past the kerbs in a turn.
#
# Pure pursuit (crowdsim.vehicle) does not follow a turn of its route exactly: it cuts the inner
# corner, by more the faster it goes (its look-ahead grows with speed), and swings out past the
# lane after it. Where the body goes, a walker must see carriageway, or it stands there as if on
# the sidewalk and never stops to check. A fillet is a rectangle of carriageway added there,
# sized by a TurnSweep: how far past the kerbs the body went in drives along the world's routes
# from a creep to top speed, plus FILLET_MARGIN_M all round.

FILLET_MARGIN_M = 0.15  # added to every measured sweep (metres)
SHARP_TURN_RAD = np.deg2rad(30.0)  # a route turn this sharp or sharper gets fillets


@dataclass(frozen=True)
class TurnSweep:
    """How far the car's body goes past the kerbs of a right-angle turn from the centre of the
    right-hand lane of one road into the right-hand lane of the other (traffic keeps right;
    metres, without margin; zeros: nowhere).

    Right turn (towards the lane's own kerb): the body cuts the inner kerb corner. Past each of
    the two kerbs it reaches at most ``right_cut_m`` from the corner along the bisector, except
    within ``right_kerb_out_m`` of the kerb, where it reaches ``right_kerb_along_m`` along it
    (the ends of the cut, where the body's edge meets the kerb at a shallow angle).

    Left turn (across the opposite lane): the body swings out past the outer (right) kerb of
    the road it turns into: each ``(from_m, to_m, out_m)`` of ``left_runout`` is a stretch from
    ``from_m`` to ``to_m`` past the turn's corner (where the two lane centre lines meet) along
    which it goes up to ``out_m`` past that kerb.
    """

    right_cut_m: float = 0.0
    right_kerb_out_m: float = 0.0
    right_kerb_along_m: float = 0.0
    left_runout: tuple[tuple[float, float, float], ...] = ()


@dataclass(frozen=True)
class Turn:
    """A turn of a route: where its straight legs' lines meet (`corner` f64[2], metres), the
    unit headings before (`entry`) and after (`exit`) it, and whether it turns right."""

    corner: np.ndarray
    entry: np.ndarray
    exit: np.ndarray
    right: bool


def _right_of(u: np.ndarray) -> np.ndarray:
    """The unit normal to the right of heading u f[2]."""
    return np.array([u[1], -u[0]])


def _meet(p, u, q, v) -> np.ndarray:
    """f64[2]: where the lines p + s u and q + t v cross (not parallel)."""
    s = np.linalg.solve(np.stack([u, -v], axis=1), np.asarray(q) - np.asarray(p))[0]
    return np.asarray(p) + s * np.asarray(u)


def route_turns(waypoints, join_m: float) -> list[Turn]:
    """The sharp turns (SHARP_TURN_RAD or more) of a waypoint polyline f[N, 2] (metres).

    Consecutive vertices that turn the same way, joined by segments shorter than `join_m`, are
    one turn (a sampled arc); a sharp corner is one vertex. Its corner is where the lines of
    the straight segments before and after it meet.
    """
    wp = np.asarray(waypoints, np.float64)
    seg = np.diff(wp, axis=0)
    length = np.linalg.norm(seg, axis=1)
    keep = length > 1e-9
    wp, seg, length = wp[np.concatenate([[True], keep])], seg[keep], length[keep]
    u = seg / length[:, None]
    cross = u[:-1, 0] * u[1:, 1] - u[:-1, 1] * u[1:, 0]
    bend = np.arctan2(cross, np.sum(u[:-1] * u[1:], axis=1))  # rad, at vertex wp[1:-1]
    side = np.where(np.abs(bend) > 1e-6, np.sign(bend), 0.0)
    turns, i = [], 0
    while i < len(bend):
        j = i  # vertices i..j (of wp[1:-1]) make one turn
        while side[i] and j + 1 < len(bend) and side[j + 1] == side[i] and length[j + 1] < join_m:
            j += 1
        if abs(bend[i: j + 1].sum()) >= SHARP_TURN_RAD:
            a, b = u[i], u[j + 1]
            turns.append(Turn(_meet(wp[i + 1], a, wp[j + 1], b), a, b, bool(side[i] < 0)))
        i = j + 1
    return turns


def _kerb_strip(start, along, out, s0: float, s1: float, width: float) -> np.ndarray:
    """The row f32[6] of the strip from `s0` to `s1` metres along the unit vector `along` from
    point `start` (on a kerb), reaching `width` metres from it along the unit vector `out`."""
    centre = np.asarray(start) + 0.5 * (s0 + s1) * along + 0.5 * width * out
    return _row(centre, along, 0.5 * (s1 - s0), 0.5 * width)


def _corner_cut(kerb_corner, entry, exit_, depth: float) -> np.ndarray:
    """The row f32[6] of the rectangle that holds the wedge beyond the inner kerb corner of a
    right turn (between the entry road's kerb, back along -`entry`, and the exit road's, along
    `exit_`) up to `depth` metres from the corner along its bisector. Its other half lies on
    the two roads."""
    w = (exit_ - entry) / np.linalg.norm(exit_ - entry)  # the bisector, away from the roads
    half_angle = 0.5 * np.arccos(np.clip(np.dot(-entry, exit_), -1.0, 1.0))
    return _row(np.asarray(kerb_corner) + 0.5 * depth * w, np.array([w[1], -w[0]]),
                depth * np.tan(half_angle), 0.5 * depth)


def turn_fillets(turn: Turn, lane_width: float, sweep: TurnSweep,
                 margin: float = FILLET_MARGIN_M) -> list[np.ndarray]:
    """The fillet rows f32[6] of one turn of a route along lane centres (`lane_width` metres
    lanes: the lane's own kerb is half a lane to its right): the `sweep` plus `margin`."""
    k, m = 0.5 * lane_width, margin
    a, b, p = turn.entry, turn.exit, turn.corner
    ra, rb = _right_of(a), _right_of(b)
    rows = []
    if turn.right and sweep.right_cut_m > 0.0:
        corner = _meet(p + k * ra, a, p + k * rb, b)
        rows.append(_corner_cut(corner, a, b, sweep.right_cut_m + m))
        out, along = sweep.right_kerb_out_m + m, sweep.right_kerb_along_m + m
        rows.append(_kerb_strip(corner, b, rb, 0.0, along, out))  # the exit road's kerb
        rows.append(_kerb_strip(corner, -a, ra, 0.0, along, out))  # the entry road's kerb
    if not turn.right:
        for s0, s1, out in sweep.left_runout:
            rows.append(_kerb_strip(p + k * rb, b, rb, s0 - m, s1 + m, out + m))
    return rows


def route_fillets(routes, lane_width: float, sweep: TurnSweep) -> np.ndarray:
    """f32[F, 6]: the fillets (:func:`turn_fillets`) of every sharp turn of the waypoint
    polylines `routes` (each f[N, 2], lane centres), a fillet that two routes share once."""
    rows = {}
    for wp in routes:
        for turn in route_turns(wp, lane_width):
            for row in turn_fillets(turn, lane_width, sweep):
                rows.setdefault(tuple(np.round(row, 3)), row)
    return np.stack(list(rows.values())) if rows else np.zeros((0, 6), np.float32)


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
