"""The ego vehicle: a kinematic bicycle that follows a route by pure pursuit.

Steering comes from the route; the longitudinal input is a throttle in [-1, 1] (positive
accelerates, negative brakes). The paper's four discrete actions (Table II) are rows of
:data:`ACTION_THROTTLE`.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from crowdsim.arrays import device_array
from crowdsim.geometry import resample_polyline, to_local

ACTION_THROTTLE = (-1.0, -0.4, 0.2, 1.0)  # a0 full brake, a1 decelerate, a2, a3 accelerate
ROUTE_SPACING_M = 1.0
_PROGRESS_WINDOW = 6  # route segments searched ahead each frame (speed * dt << window)


@dataclass(frozen=True)
class VehicleParams:
    """Vehicle geometry and limits (metres, seconds, m/s, m/s^2, radians)."""

    length_m: float = 4.5
    width_m: float = 2.0
    wheelbase_m: float = 2.9
    accel_max: float = 3.0  # m/s^2 at throttle +1
    brake_max: float = 6.0  # m/s^2 at throttle -1
    max_speed: float = 15.0  # m/s, what the car can physically reach
    max_steer_rad: float = 0.6
    speed_limit: float = 10.0  # m/s, the legal limit (violations are recorded, not prevented)
    corner_speed: float = 4.0  # m/s, advisory speed through a sharp turn
    comfort_decel: float = 2.0  # m/s^2, used to slow down ahead of a turn


@struct.dataclass
class Route:
    """A path resampled every ROUTE_SPACING_M metres and padded to W points."""

    xy: jax.Array  # f32[W, 2], metres
    n: jax.Array  # i32[], number of valid points (>= 2)
    spacing_m: jax.Array  # f32[], distance between consecutive points (<= ROUTE_SPACING_M)
    length_m: jax.Array  # f32[], total length
    advisory_speed: jax.Array  # f32[W], m/s: slow down ahead of sharp turns


@struct.dataclass
class Vehicle:
    """Ego state. ``progress_m`` never decreases."""

    pos: jax.Array  # f32[2], metres (box centre)
    yaw: jax.Array  # f32[], radians
    speed: jax.Array  # f32[], m/s, >= 0
    seg: jax.Array  # i32[], index of the route segment the car is on
    progress_m: jax.Array  # f32[], arc length travelled along the route
    arrived: jax.Array  # bool[]


def build_route(waypoints: np.ndarray, pad_to: int, params: VehicleParams) -> Route:
    """Resample a waypoint polyline f[N, 2] into a padded :class:`Route` of `pad_to` points."""
    xy = resample_polyline(waypoints, ROUTE_SPACING_M)
    n = len(xy)
    if n > pad_to:
        raise ValueError(f"route has {n} points, more than pad_to={pad_to}")
    # Sharp turns of the original polyline, as arc-length positions along the route.
    wp = np.asarray(waypoints, dtype=np.float64)
    seg = np.diff(wp, axis=0)
    lens = np.linalg.norm(seg, axis=1)
    keep = lens > 1e-9
    seg, lens = seg[keep], lens[keep]
    cum = np.concatenate([[0.0], np.cumsum(lens)])
    # The points are evenly spaced in arc length (not in chord: across a corner near the
    # start, the first two points are closer than that).
    spacing = float(cum[-1]) / max(n - 1, 1)
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    turn = np.abs((np.diff(heading) + np.pi) % (2 * np.pi) - np.pi)
    corner_s = cum[1:-1][turn > np.deg2rad(30.0)]
    s = np.arange(n) * spacing
    adv = np.full(n, np.inf)
    for cs in corner_s:
        ahead = np.clip(cs - s, 0.0, None)
        after = s > cs + 6.0  # the car is past the turn
        v = np.sqrt(params.corner_speed**2 + 2.0 * params.comfort_decel * ahead)
        adv = np.minimum(adv, np.where(after, np.inf, v))
    adv = np.minimum(adv, params.max_speed)
    pad = pad_to - n
    return Route(
        xy=device_array(np.concatenate([xy, np.repeat(xy[-1:], pad, 0)]), np.float32),
        n=device_array(n, np.int32),
        spacing_m=device_array(spacing, np.float32),
        length_m=device_array(s[-1], np.float32),
        advisory_speed=device_array(np.concatenate([adv, np.repeat(adv[-1:], pad)]), np.float32),
    )


def start_on(route: Route, speed: float = 0.0) -> Vehicle:
    """A vehicle at the start of `route`, heading along its first segment."""
    d = route.xy[1] - route.xy[0]
    return Vehicle(
        pos=route.xy[0],
        yaw=jnp.arctan2(d[1], d[0]),
        speed=jnp.asarray(speed, jnp.float32),
        seg=jnp.asarray(0, jnp.int32),
        progress_m=jnp.asarray(0.0, jnp.float32),
        arrived=jnp.asarray(False),
    )


def throttle_of(action):
    """f32[...] throttle of discrete action indices i32[...] (paper Table II)."""
    return jnp.asarray(ACTION_THROTTLE, jnp.float32)[action]


def step(car: Vehicle, throttle, route: Route, params: VehicleParams, dt: float) -> Vehicle:
    """Advance the car one frame of `dt` seconds under `throttle` in [-1, 1].

    An arrived car stays where it is.
    """
    throttle = jnp.clip(throttle, -1.0, 1.0)
    accel = jnp.where(throttle >= 0.0, throttle * params.accel_max, throttle * params.brake_max)
    speed = jnp.clip(car.speed + accel * dt, 0.0, params.max_speed)

    # Pure pursuit towards a point a speed-dependent distance ahead along the route.
    lookahead = jnp.clip(2.0 + 0.6 * speed, 3.0, 12.0)
    target_i = jnp.minimum(car.seg + 1 + jnp.ceil(lookahead / ROUTE_SPACING_M).astype(jnp.int32),
                           route.n - 1)
    target = to_local(route.xy[target_i], car.pos, car.yaw)
    dist = jnp.maximum(jnp.sqrt(jnp.sum(target * target)), 1e-3)
    alpha = jnp.arctan2(target[1], target[0])
    steer = jnp.clip(
        jnp.arctan2(2.0 * params.wheelbase_m * jnp.sin(alpha), dist),
        -params.max_steer_rad,
        params.max_steer_rad,
    )
    yaw = car.yaw + speed / params.wheelbase_m * jnp.tan(steer) * dt
    pos = car.pos + speed * dt * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])

    seg, along = _project(route, pos, car.seg)
    progress = jnp.maximum(car.progress_m, (seg.astype(jnp.float32) + along) * route.spacing_m)
    arrived = car.arrived | (progress >= route.length_m - 0.5)
    keep = car.arrived
    return Vehicle(
        pos=jnp.where(keep, car.pos, pos),
        yaw=jnp.where(keep, car.yaw, yaw),
        speed=jnp.where(keep, 0.0, speed),
        seg=jnp.where(keep, car.seg, seg),
        progress_m=jnp.where(keep, car.progress_m, progress),
        arrived=arrived,
    )


def _project(route: Route, pos, seg0):
    """Nearest route segment to `pos` among a few ahead of `seg0`: (i32 segment, f32 fraction)."""
    idx = jnp.minimum(seg0 + jnp.arange(_PROGRESS_WINDOW), route.n - 2)
    a = route.xy[idx]
    ab = route.xy[idx + 1] - a
    t = jnp.clip(jnp.sum((pos - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-9), 0.0, 1.0)
    gap = pos - (a + t[:, None] * ab)
    best = jnp.argmin(jnp.sum(gap * gap, -1))
    return jnp.maximum(idx[best], seg0), t[best]
