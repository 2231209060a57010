"""Pedestrians: padded fixed-size state and their one-frame straight-line walking dynamics.

Each pedestrian belongs to a spawn group (a landmark, or an intersection spawn area) with K
candidate points. It spawns at a random candidate point and walks in a straight line, at a
constant speed drawn uniformly from [0.2, 1.8] m/s, to a random candidate point of its group; on
arrival it picks the next one. Destinations come from a counter-based hash of a per-pedestrian
seed and the number of legs walked, so they need no random key inside the time loop and the NumPy
reference can reproduce them bit for bit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

SPEED_RANGE_MPS = (0.2, 1.8)
RADIUS_M = 0.3
_GOLDEN = 0x9E3779B9


@struct.dataclass
class Pedestrians:
    """Padded pedestrian state; slots with ``active == False`` are ignored everywhere."""

    pos: jax.Array  # f32[P, 2], metres
    dest: jax.Array  # f32[P, 2], metres, the point walked to
    speed: jax.Array  # f32[P], m/s
    active: jax.Array  # bool[P]
    group: jax.Array  # i32[P], spawn group (landmark) index; 0 for unused slots
    leg: jax.Array  # u32[P], number of destinations reached so far
    seed: jax.Array  # u32[P], per-pedestrian seed of the destination hash
    waiting: jax.Array  # bool[P], stood still this frame to let the car pass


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


def spawn(key, group, active, points, n_points, speed_range=SPEED_RANGE_MPS) -> Pedestrians:
    """Place pedestrians at random candidate points of their groups.

    key: PRNG key; group: i32[P] group of each slot; active: bool[P]; points: f32[G, K, 2]
    candidate points (padded); n_points: i32[G] valid points per group.
    """
    k_start, k_speed, k_seed = jax.random.split(key, 3)
    n = n_points[group]
    start = jax.random.randint(k_start, group.shape, 0, jnp.iinfo(jnp.int32).max) % n
    speed = jax.random.uniform(
        k_speed, group.shape, minval=speed_range[0], maxval=speed_range[1], dtype=jnp.float32
    )
    seed = jax.random.bits(k_seed, group.shape, dtype=jnp.uint32)
    leg = jnp.zeros(group.shape, jnp.uint32)
    dest = points[group, destination_index(seed, leg, n)]
    return Pedestrians(
        pos=points[group, start],
        dest=dest,
        speed=speed,
        active=active,
        group=group,
        leg=leg,
        seed=seed,
        waiting=jnp.zeros(group.shape, bool),
    )


def step(peds: Pedestrians, points, n_points, dt: float) -> Pedestrians:
    """Advance every pedestrian by one frame of `dt` seconds (inactive slots do not move)."""
    delta = peds.dest - peds.pos
    dist = jnp.sqrt(jnp.sum(delta * delta, axis=-1))
    reach = peds.speed * dt
    arrived = dist <= reach
    frac = jnp.where(arrived, 1.0, reach / jnp.maximum(dist, 1e-6))
    moved = peds.pos + delta * frac[:, None]
    leg = peds.leg + arrived.astype(jnp.uint32)
    next_dest = points[peds.group, destination_index(peds.seed, leg, n_points[peds.group])]
    active = peds.active[:, None]
    return peds.replace(
        pos=jnp.where(active, moved, peds.pos),
        dest=jnp.where(arrived[:, None] & active, next_dest, peds.dest),
        leg=jnp.where(peds.active, leg, peds.leg),
        waiting=jnp.zeros_like(peds.waiting),
    )


def velocity(peds: Pedestrians):
    """f32[P, 2] m/s: current walking velocity (zero for inactive or waiting pedestrians)."""
    delta = peds.dest - peds.pos
    dist = jnp.sqrt(jnp.sum(delta * delta, axis=-1, keepdims=True))
    v = delta / jnp.maximum(dist, 1e-6) * peds.speed[:, None]
    return jnp.where((peds.active & ~peds.waiting)[:, None] & (dist > 1e-6), v, 0.0)


def yield_to_car(
    old: Pedestrians, moved: Pedestrians, car_pos, car_yaw, zone, dt: float
) -> Pedestrians:
    """Pedestrians keep out of the space around and in front of the car.

    zone = (behind_m, ahead_m, half_width_m, body_half_length_m): a rectangle in the car frame
    (x forward, y left). A pedestrian whose move would take it into the zone waits where it is.
    A pedestrian inside the zone (the zone moved onto it) steps sideways, at its walking speed,
    out of the car's way: away from the car when beside its body, otherwise towards the side of
    its destination. Nobody walks into the car; the car can still drive into somebody.
    """
    behind, ahead, half_w, body_half_len = zone
    c, s = jnp.cos(car_yaw), jnp.sin(car_yaw)

    def local(pos):
        d = pos - car_pos
        return c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]

    def inside(x, y):
        return (x >= -behind) & (x <= ahead) & (jnp.abs(y) <= half_w)

    x_old, y_old = local(old.pos)
    inside_old = inside(x_old, y_old) & old.active
    wait = inside(*local(moved.pos)) & ~inside_old & old.active
    _, y_dest = local(old.dest)
    beside = jnp.abs(x_old) <= body_half_len
    side = jnp.where(beside, jnp.sign(y_old), jnp.sign(y_dest))
    side = jnp.where(side == 0, 1.0, side)
    left = jnp.stack([-s, c])
    escape = old.pos + (side * old.speed * dt)[:, None] * left
    hold = (wait | inside_old)[:, None]
    return moved.replace(
        pos=jnp.where(inside_old[:, None], escape, jnp.where(wait[:, None], old.pos, moved.pos)),
        dest=jnp.where(hold, old.dest, moved.dest),
        leg=jnp.where(wait | inside_old, old.leg, moved.leg),
        waiting=wait,
    )
