"""Time to collision (TTC) between the car's body and walkers, the surrogate safety measure of
traffic engineering (Hayward 1972): how long, if nobody changed speed or direction, until the
two touch. A near miss is a moment at which car and walker are not touching but their TTC is
below a threshold (commonly 1.5 s).

The car is its body (a ``length_m`` x ``width_m`` box centred on its position, heading its yaw)
moving at a constant velocity; a walker is a disc of ``radius_m`` moving at a constant velocity.
In the car's frame the walker's centre moves on a ray ``p + t v`` (relative position and
velocity), and the two touch exactly when that centre lies in the box's Minkowski sum with the
disc: a rounded rectangle, the union of two slabs (the box widened by the radius along its
length, and along its width) and four circles of the radius about the box's corners. The TTC is
the first time t >= 0 at which the ray enters that union: the least of the ray's entry times
into its six parts. A walker the car moves away from, one standing beside a car that drives
past it (relative velocity along the side), or one standing ahead of a stopped car never enters:
its TTC is inf; one walking at a standing car has a finite TTC (whoever moves).

A near miss is a conflict the car drives into: a walker not touching the car (TTC > 0; TTC 0
is a contact, which the engine counts as a collision) whose TTC is under the threshold and whose
first touch would be on the car's front (its bumper or front corners, where the car's own
velocity points into the walker: v_car . n > 0 for the box's outward normal n at the touch).
The walker model never walks into a vehicle's body (it stops short of it), so a walker walking
at a standing car, or into the side of a passing one, cannot collide and is no near miss; only
the car's motion can bring a walker into contact.
"""

from __future__ import annotations

import jax.numpy as jnp

from crowdsim.geometry import box_disc_distance, to_local

# Points and velocities go in as separate x and y arrays: reductions over a trailing axis of 2
# (or of the 4 corners) compile to slow loops on the CPU; the same arithmetic written out per
# component is one elementwise fusion (and gives the same floats).

def _slab(p, v, half):
    """(t_lo, t_hi) f[...] s: when p + t v (one axis, metres and m/s) is inside [-half, half];
    an axis along which the point does not move is inside for ever (-inf, inf) or never."""
    still = v == 0.0
    safe_v = jnp.where(still, 1.0, v)
    t1, t2 = (-half - p) / safe_v, (half - p) / safe_v
    inside = jnp.abs(p) <= half
    t_lo = jnp.where(still, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(t1, t2))
    t_hi = jnp.where(still, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(t1, t2))
    return t_lo, t_hi


def _box_entry(px, py, vx, vy, half_x, half_y):
    """f[...] s: first time t >= 0 at which (px, py) + t (vx, vy) enters the origin-centred box
    of half extents (half_x, half_y) metres, for points outside it (the slab method); inf when
    never."""
    lo_x, hi_x = _slab(px, vx, half_x)
    lo_y, hi_y = _slab(py, vy, half_y)
    enter, leave = jnp.maximum(lo_x, lo_y), jnp.minimum(hi_x, hi_y)
    hit = (enter <= leave) & (leave >= 0.0)
    return jnp.where(hit, jnp.maximum(enter, 0.0), jnp.inf)


def _circle_entry(dx, dy, vx, vy, radius):
    """f[...] s: first time t >= 0 at which (dx, dy) + t (vx, vy) comes within `radius` metres
    of the origin, for points farther than that; inf when never."""
    b = dx * vx + dy * vy  # < 0: closing in
    c = (dx * dx + dy * dy) - radius * radius  # > 0: outside
    disc = b * b - (vx * vx + vy * vy) * c
    hit = (b < 0.0) & (disc >= 0.0)
    # The smaller root of |v|^2 t^2 + 2 b t + c = 0, written c / (-b + sqrt(disc)): no
    # cancellation, and no division by |v|^2 (the denominator is > 0 where b < 0).
    t = c / jnp.where(hit, -b + jnp.sqrt(jnp.maximum(disc, 0.0)), 1.0)
    return jnp.where(hit, jnp.maximum(t, 0.0), jnp.inf)


def _relative_motion(car_pos, car_yaw, car_vel, ped_pos, ped_vel):
    """(p, v) f[P, 2]: each walker's position (m) and velocity relative to the car (m/s) in the
    car's frame (x ahead, y to the left)."""
    p = to_local(ped_pos, car_pos, car_yaw)
    v = to_local(ped_vel - car_vel, jnp.zeros(2, p.dtype), car_yaw)  # rotated into the frame
    return p, v


def _ttc_local(p, v, hl, hw, radius_m):
    """f[P] s: :func:`time_to_collision` of relative positions and velocities `p`, `v` against
    the box of half extents (hl, hw) metres."""
    px, py, vx, vy = p[..., 0], p[..., 1], v[..., 0], v[..., 1]
    ttc = jnp.minimum(_box_entry(px, py, vx, vy, hl + radius_m, hw),
                      _box_entry(px, py, vx, vy, hl, hw + radius_m))
    for cx, cy in ((hl, hw), (hl, -hw), (-hl, hw), (-hl, -hw)):  # the four rounded corners
        ttc = jnp.minimum(ttc, _circle_entry(px - cx, py - cy, vx, vy, radius_m))
    touching = box_disc_distance(p, hl, hw) <= radius_m
    return jnp.where(touching, 0.0, ttc).astype(p.dtype)


def _drives_into_local(p, v, ttc_s, car_vel, car_yaw, hl):
    """bool[P]: :func:`car_drives_into` of relative positions and velocities `p`, `v`."""
    finite = jnp.isfinite(ttc_s)
    touch_x = p[..., 0] + jnp.where(finite, ttc_s, 0.0) * v[..., 0]
    forward = jnp.sum(car_vel * jnp.stack([jnp.cos(car_yaw), jnp.sin(car_yaw)])) > 0.0
    return finite & forward & (touch_x > hl)


def time_to_collision(car_pos, car_yaw, car_vel, length_m, width_m, ped_pos, ped_vel, radius_m):
    """Seconds until each walker's disc first touches the car's box, both at constant velocity.

    car_pos: f32[2] m, box centre; car_yaw: f32[] rad; car_vel: f32[2] m/s; length_m, width_m:
    the box (m); ped_pos, ped_vel: f32[P, 2] m, m/s; radius_m: the walkers' radius (m).
    Returns f32[P] s: 0 for a walker touching the car now (distance to the box <= radius, the
    contact of :func:`crowdsim.pedestrians.body_gap`), inf for one that never will.
    """
    p, v = _relative_motion(car_pos, car_yaw, car_vel, ped_pos, ped_vel)
    return _ttc_local(p, v, 0.5 * length_m, 0.5 * width_m, radius_m)


def car_drives_into(car_pos, car_yaw, car_vel, length_m, ped_pos, ped_vel, ttc_s):
    """bool[P]: the car's own motion closes the gap where each walker would first touch it: the
    touch, at ``ttc_s`` (f32[P] s of :func:`time_to_collision`), lies beyond the car's front
    (its bumper or front corners, local x > length_m / 2) and the car moves forward. False for
    a walker that never touches (inf).

    car_pos f32[2] m, car_yaw f32[] rad, car_vel f32[2] m/s, ped_pos/ped_vel f32[P, 2] m, m/s.
    """
    p, v = _relative_motion(car_pos, car_yaw, car_vel, ped_pos, ped_vel)
    return _drives_into_local(p, v, ttc_s, car_vel, car_yaw, 0.5 * length_m)


def front_conflicts(car_pos, car_yaw, car_vel, length_m, width_m, ped_pos, ped_vel, radius_m):
    """(TTC f32[P] s, driven into bool[P]): :func:`time_to_collision` and
    :func:`car_drives_into` in one pass (the walkers moved into the car's frame once)."""
    p, v = _relative_motion(car_pos, car_yaw, car_vel, ped_pos, ped_vel)
    ttc = _ttc_local(p, v, 0.5 * length_m, 0.5 * width_m, radius_m)
    return ttc, _drives_into_local(p, v, ttc, car_vel, car_yaw, 0.5 * length_m)


def near_miss(ttc_s, driven_into, active, threshold_s):
    """bool[]: whether some walker in the scene (`active` bool[P]) not touching the car (TTC
    > 0: a touching one is a contact) has a TTC (`ttc_s` f32[P] s) under `threshold_s` on a
    touch the car drives into (`driven_into` bool[P], :func:`car_drives_into`)."""
    return jnp.any(active & driven_into & (ttc_s > 0.0) & (ttc_s < threshold_s))
