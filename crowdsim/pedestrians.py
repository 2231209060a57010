"""Pedestrians: padded fixed-size state and the one walker model of every world.

Each pedestrian belongs to a spawn group (a landmark, or an intersection spawn area) with K
candidate points. It appears at one of its group's spawn points and walks in a straight line, at
a constant speed drawn uniformly from [0.2, 1.8] m/s, to a point of its group; on arrival it picks
the next one. Reaching an exit point (a point past the group's spawn points) it leaves the scene.
Destinations come from a counter-based hash of a per-pedestrian seed and the number of legs
walked, so they need no random key inside the time loop and the NumPy reference reproduces them
bit for bit.

How walkers treat the car (:class:`WalkerParams`) follows CARLA's walkers, the simulator the
paper ran in (CARLA 0.9, ``carla::nav::WalkerManager`` and ``WalkerEventStopAndCheck``):

- **Stop and check at the kerb.** Where a walker's straight leg leaves the sidewalk for the
  carriageway (road or crosswalk: the scene's ``roads``), it stops at the kerb, its body (a
  disc of ``RADIUS_M``) short of the carriageway, so a car whose body keeps to the
  carriageway never touches a waiting walker. It waits there while the car is
  within ``check_distance_m`` (CARLA: ``HasVehicleNear(walker, 6.0 m, ...)``; here the distance
  from the walker's edge to the car body, in any direction) and walks on as soon as it is not.
  After ``timeout_s`` of waiting (CARLA 0.9: 60 s) it gives up and takes a new route from where
  it stands (its next destination).
- **No yielding on the carriageway.** A walker already on the carriageway keeps walking, in
  front of the car whatever its speed.
- **The car's body is an obstacle** (CARLA adds vehicles to the walkers' crowd as obstacles): a
  walker never steps to within ``body_clearance_m`` of the car body closer than it already was;
  it stays where it is and turns to its next destination. Moves that keep or widen the gap are
  free, so nobody walks into a standing car from any side, and a walker the car came up to can
  walk away. The car can still drive into somebody: that is a contact.

The defaults are CARLA's (6 m, 60 s) and a clearance of 0.2 m (about the gap CARLA's crowd
keeps between agents); they were chosen once, from CARLA, not tuned to any driver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from crowdsim.geometry import box_disc_distance, to_local

SPEED_RANGE_MPS = (0.2, 1.8)
RADIUS_M = 0.3
_GOLDEN = 0x9E3779B9


@dataclass(frozen=True)
class WalkerParams:
    """How walkers treat the car (metres, seconds); see the module docstring.

    check_distance_m: a walker at the kerb waits while its edge is within this distance of the
    car body (CARLA: 6 m). timeout_s: it gives up waiting and re-routes after this long (CARLA
    0.9: 60 s). body_clearance_m: it never steps closer than this to the car body.
    """

    check_distance_m: float = 6.0
    timeout_s: float = 60.0
    body_clearance_m: float = 0.2

    def __post_init__(self):
        checks = {
            "check_distance_m": (self.check_distance_m, "a finite number >= 0", 0.0, False),
            "timeout_s": (self.timeout_s, "a finite number > 0", 0.0, True),
            "body_clearance_m": (self.body_clearance_m, "a finite number >= 0", 0.0, False),
        }
        for name, (value, want, low, strict) in checks.items():
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            ok = ok and math.isfinite(value) and (value > low if strict else value >= low)
            if not ok:
                raise ValueError(f"WalkerParams.{name}: must be {want} (got {value!r})")


@struct.dataclass
class Pedestrians:
    """Padded pedestrian state; slots with ``active == False`` are ignored everywhere."""

    pos: jax.Array  # f32[P, 2], metres
    dest: jax.Array  # f32[P, 2], metres, the point walked to
    speed: jax.Array  # f32[P], m/s
    active: jax.Array  # bool[P]: in the scene now (present and appeared)
    present: jax.Array  # bool[P]: takes part in this run and has not left at an exit
    appear_frame: jax.Array  # i32[P]: frame at which a present slot enters the scene
    group: jax.Array  # i32[P], spawn group (landmark) index; 0 for unused slots
    leg: jax.Array  # u32[P], number of destinations reached (or given up) so far
    seed: jax.Array  # u32[P], per-pedestrian seed of the destination hash
    waiting: jax.Array  # bool[P]: stood still this frame (at the kerb, or kept off the car)
    wait_s: jax.Array  # f32[P]: seconds waited so far at the kerb it stands at
    exit_dest: jax.Array  # bool[P]: its destination is an exit (it leaves on arrival)
    # bool[P]: its disc touches a carriageway of its group (:func:`touches_road` of ``pos``),
    # kept with the position so that a frame's kerb test looks at the moved position only.
    # Set it with every change of ``pos`` (:func:`relocated`).
    on_road: jax.Array
    # Its group's, copied per slot at spawn (the frame step gathers its group's points and
    # carriageways from the scene: small tables, where a copy per slot would be read from
    # memory at every frame):
    n_dest: jax.Array  # i32[P]: points of its group (destinations)
    first_exit: jax.Array  # i32[P]: index of its group's first exit point (= n_dest: none)


def walking(pos, dest, speed, scene, active=None, group=None, seed=None) -> Pedestrians:
    """Pedestrians f32[P, 2] at `pos` walking to `dest` at `speed` f32[P] m/s in `scene` (its
    ``points``, ``n_points``, ``n_spawn_points``, ``roads``), in it now (``active``, default
    all), of group 0 unless `group` says otherwise, nobody waiting."""
    pos = jnp.asarray(pos, jnp.float32)
    n = pos.shape[0]
    active = jnp.ones(n, bool) if active is None else jnp.asarray(active, bool)
    group = jnp.zeros(n, jnp.int32) if group is None else jnp.asarray(group, jnp.int32)
    return Pedestrians(
        pos=pos,
        dest=jnp.asarray(dest, jnp.float32),
        speed=jnp.broadcast_to(jnp.asarray(speed, jnp.float32), (n,)),
        active=active,
        present=active,
        appear_frame=jnp.zeros(n, jnp.int32),
        group=group,
        leg=jnp.zeros(n, jnp.uint32),
        seed=(jnp.arange(n, dtype=jnp.uint32) * jnp.uint32(0x9E3779B1) if seed is None
              else jnp.asarray(seed, jnp.uint32)),
        waiting=jnp.zeros(n, bool),
        wait_s=jnp.zeros(n, jnp.float32),
        exit_dest=jnp.zeros(n, bool),
        n_dest=scene.n_points[group],
        first_exit=scene.n_spawn_points[group],
        on_road=touches_road(pos, group, scene),
    )


def hash_u32(x):
    """A 32-bit integer mix (Wellons' lowbias32); u32[...] -> u32[...]."""
    x = x.astype(jnp.uint32)
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def destination_index(seed, leg, n_points):
    """Candidate point index in [0, n_points) for leg `leg` of a pedestrian. i32[...]."""
    h = hash_u32(seed ^ (leg.astype(jnp.uint32) * jnp.uint32(_GOLDEN)))
    return (h % jnp.maximum(n_points, 1).astype(jnp.uint32)).astype(jnp.int32)


def slot_bits(seed, slot, stream: int):
    """u32[P]: the random bits of stream `stream` for slots `slot` u32[P] of a run whose seed is
    `seed` u32[2] (one threefry draw per run; the rest is an integer hash, cheap enough for an
    env that resets at every step of every episode)."""
    x = hash_u32(seed[0] ^ (slot * jnp.uint32(_GOLDEN) + jnp.uint32(stream)))
    return hash_u32(x ^ seed[1])


def unit_float(bits):
    """u32[...] -> f32[...] uniform in [0, 1) (the top 24 bits)."""
    return (bits >> 8).astype(jnp.float32) * jnp.float32(2.0**-24)


def place(seed, slot, group, present, appear_frame, scene):
    """The pedestrians of one run: where they appear, how fast and where they walk.

    seed: u32[2] the run's seed; slot: u32[P] slot numbers (the streams); group: i32[P];
    present: bool[P]; appear_frame: i32[P] (those at 0 are in the scene from the start);
    scene: anything with ``points`` f32[G, K, 2], ``n_points``, ``n_spawn_points`` i32[G] and
    ``roads`` f32[G, R, 6] (a :class:`crowdsim.world.Scene`). Each appears at one of the first
    n_spawn_points of its group and walks to its points in the order of its destination hash.
    """
    n_dest, first_exit = scene.n_points[group], scene.n_spawn_points[group]
    start = slot_bits(seed, slot, 3) % jnp.maximum(first_exit, 1).astype(jnp.uint32)
    pos = scene.points[group, start.astype(jnp.int32)]
    lo, hi = SPEED_RANGE_MPS
    ped_seed = slot_bits(seed, slot, 5)
    leg = jnp.zeros(slot.shape, jnp.uint32)
    first = destination_index(ped_seed, leg, n_dest)
    return Pedestrians(
        pos=pos,
        dest=scene.points[group, first],
        speed=jnp.float32(lo) + jnp.float32(hi - lo) * unit_float(slot_bits(seed, slot, 4)),
        active=present & (appear_frame <= 0),
        present=present,
        appear_frame=appear_frame,
        group=group,
        leg=leg,
        seed=ped_seed,
        waiting=jnp.zeros(slot.shape, bool),
        wait_s=jnp.zeros(slot.shape, jnp.float32),
        exit_dest=first >= first_exit,
        n_dest=n_dest,
        first_exit=first_exit,
        on_road=touches_road(pos, group, scene),
    )


def on_carriageway(pos, roads, radius: float = 0.0):
    """bool[P]: whether discs of `radius` metres at points f32[P, 2] touch any carriageway of
    ``roads``, f32[R, 6] (the same for every point) or f32[P, R, 6] (each point's own); with
    radius 0 (the default), whether the points lie on one. One point f32[2] with roads f32[R, 6]
    gives bool[].

    A carriageway is a rectangle (centre x, centre y, unit direction x, y, half length, half
    width), metres; padding rows have a negative half length and hold nothing. A disc touches
    a rectangle when its centre is within `radius` of it (the rectangle's rounded outline).
    """
    d = pos[..., None, :] - roads[..., 0:2]
    along = d[..., 0] * roads[..., 2] + d[..., 1] * roads[..., 3]
    across = d[..., 1] * roads[..., 2] - d[..., 0] * roads[..., 3]
    out_along = jnp.maximum(jnp.abs(along) - roads[..., 4], 0.0)
    out_across = jnp.maximum(jnp.abs(across) - roads[..., 5], 0.0)
    touches = out_along * out_along + out_across * out_across <= jnp.float32(radius * radius)
    return jnp.any(touches & (roads[..., 4] >= 0.0), axis=-1)


def carriageways(peds: Pedestrians, scene):
    """f32[P, R, 6]: the carriageways each pedestrian's group can reach (``scene.roads`` of
    its group), the rectangles its kerb test (:func:`on_carriageway`) looks at."""
    return scene.roads[peds.group]


def touches_road(pos, group, scene):
    """bool[P]: whether walkers (discs of ``RADIUS_M``) at f32[P, 2] of groups i32[P] (or one
    walker, f32[2] of group i32[]) touch a
    carriageway of their group in `scene` (anything with ``roads`` f32[G, R, 6]): the kerb
    test of :func:`step`, the value of :attr:`Pedestrians.on_road`."""
    return on_carriageway(pos, scene.roads[group], RADIUS_M)


def relocated(peds: Pedestrians, pos, scene) -> Pedestrians:
    """`peds` moved to `pos` f32[P, 2] (their ``on_road`` with them): how to set positions by
    hand, e.g. in a test; ``peds.replace(pos=...)`` alone would leave ``on_road`` stale."""
    pos = jnp.asarray(pos, jnp.float32)
    return peds.replace(pos=pos, on_road=touches_road(pos, peds.group, scene))


def squared_norm(v):
    """f32[...]: x * x + y * y of vectors f32[..., 2], rounded as ``jnp.sum(v * v, -1)`` is (each
    square, then their sum). Written out, since XLA's CPU backend makes a reduction over an
    axis of two a pass of its own; each square goes through a max with 0 (exact: it is >= 0)
    so that no compiled program fuses a square and the sum into one multiply-add, whose
    rounding would differ from one program to another."""
    x2 = jnp.maximum(v[..., 0] * v[..., 0], 0.0)
    y2 = jnp.maximum(v[..., 1] * v[..., 1], 0.0)
    return x2 + y2


def body_gap(pos, car_pos, car_yaw, vehicle):
    """f32[P] metres from each pedestrian's edge (disc of RADIUS_M) to the car body (a
    vehicle.length_m x vehicle.width_m box at car_pos, heading car_yaw); <= 0 is a contact.
    The one contact formula of every world."""
    local = to_local(pos, car_pos, car_yaw)
    return box_disc_distance(local, 0.5 * vehicle.length_m, 0.5 * vehicle.width_m) - RADIUS_M


def step(peds: Pedestrians, car, scene, vehicle, walkers: WalkerParams, frame, dt: float):
    """Advance every pedestrian by one frame of `dt` seconds around the car where it now is.

    car: the :class:`crowdsim.vehicle.Vehicle` after its own move this frame; scene: anything
    with ``points`` f32[G, K, 2] and ``roads`` f32[G, R, 6] (a :class:`crowdsim.world.Scene`;
    the rest of the group's data travels with each pedestrian); frame: i32[],
    the number of this frame (frames played once it is done: slots whose ``appear_frame`` it
    reaches enter the scene).
    Returns (pedestrians, gap f32[P]): the gap of :func:`body_gap` after the move, inf for the
    slots not in the scene.
    """
    active = peds.active
    delta = peds.dest - peds.pos
    dist = jnp.sqrt(jnp.sum(delta * delta, axis=-1))
    reach = peds.speed * dt
    arrives = dist <= reach
    frac = jnp.where(arrives, 1.0, reach / jnp.maximum(dist, 1e-6))
    moved = peds.pos + delta * frac[:, None]

    gap_here = body_gap(peds.pos, car.pos, car.yaw, vehicle)
    gap_moved = body_gap(moved, car.pos, car.yaw, vehicle)
    moved_on_road = touches_road(moved, peds.group, scene)
    entering = ~peds.on_road & moved_on_road
    at_kerb = active & entering & (gap_here <= walkers.check_distance_m)
    kept_off = active & (gap_moved < walkers.body_clearance_m) & (gap_moved < gap_here)
    wait_s = jnp.where(at_kerb, peds.wait_s + jnp.float32(dt), 0.0)
    gives_up = at_kerb & (wait_s >= walkers.timeout_s)
    hold = at_kerb | kept_off
    walks = active & ~hold

    arrived = walks & arrives
    leaves = arrived & peds.exit_dest
    new_dest = arrived | kept_off | gives_up
    leg = peds.leg + new_dest.astype(jnp.uint32)
    next_i = destination_index(peds.seed, leg, peds.n_dest)
    next_dest = scene.points[peds.group, next_i]
    present = peds.present & ~leaves
    now_active = present & (peds.appear_frame <= frame)
    new = peds.replace(
        pos=jnp.where(walks[:, None], moved, peds.pos),
        dest=jnp.where(new_dest[:, None], next_dest, peds.dest),
        active=now_active,
        present=present,
        leg=leg,
        waiting=hold,
        wait_s=jnp.where(gives_up, 0.0, wait_s),
        exit_dest=jnp.where(new_dest, next_i >= peds.first_exit, peds.exit_dest),
        on_road=jnp.where(walks, moved_on_road, peds.on_road),
    )
    gap = jnp.where(walks, gap_moved, gap_here)
    return new, jnp.where(now_active, gap, jnp.inf)


def velocity(peds: Pedestrians):
    """f32[P, 2] m/s: current walking velocity (zero for inactive or waiting pedestrians)."""
    delta = peds.dest - peds.pos
    dist = jnp.sqrt(squared_norm(delta))[:, None]
    v = delta / jnp.maximum(dist, 1e-6) * peds.speed[:, None]
    return jnp.where((peds.active & ~peds.waiting)[:, None] & (dist > 1e-6), v, 0.0)
