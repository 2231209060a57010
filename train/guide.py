"""A scripted creeping driver that guides exploration during training (privileged).

Why: uniformly random throttles brake on average, so a random driver hardly leaves the start
and the replay never holds a crossing; Q-learning then settles on standing still (see
docs/experiments.md). With ``TrainConfig.guide_prob = p`` an exploratory action is this
driver's with probability p (otherwise uniformly random), so the replay holds crossings that
the off-policy Double DQN target learns from. Nothing is imitated: the guide's actions are
just data, and the trained controller never sees what the guide sees (it acts on the grid and
its speed only). Exploration, and so the guide, fades with epsilon to ``eps_end``.

The guide reads the true state, so it is no baseline for the grid-only controller. It drives
at ``fast`` m/s (capped by the route's advisory speed) while nobody ahead is within ``near_m``
of the car, creeps at ``creep`` m/s otherwise, and brakes fully when a pedestrian, now or
``predict_s`` later, is in the corridor ahead closer than the stopping distance plus ``gap_m``
(with ``yield_kerb``, not for a walker waiting at the kerb: the walker model holds it there
while the car is within its check distance, so braking for it only makes both wait).
The corridor follows the route (it bends with the turn), car half width + ``margin_m`` either
side, and just in front of the bumper (``close_m``) also runs straight along the car's heading
(coming out of the turn the car points outside the route, so the route corridor alone misses
pedestrians just ahead of the bumper).
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from crowdsim import pedestrians as ped_lib
from crowdsim.geometry import to_local
from crowdsim.vehicle import ROUTE_SPACING_M


@struct.dataclass
class GuideParams:
    """Creeping driver parameters (m/s, metres, seconds)."""

    creep: float = 4.0
    fast: float = 8.0
    near_m: float = 6.0
    margin_m: float = 0.5
    predict_s: float = 0.5
    gap_m: float = 1.0
    lookahead_m: float = 12.0
    close_m: float = 1.0  # straight corridor this far ahead of the bumper, as well
    # True: no braking for a walker waiting at the kerb (``wait_s > 0``, off the carriageway),
    # which the walker model holds there while the car is within its check distance
    yield_kerb: bool = struct.field(pytree_node=False, default=False)


def _along_route(points, route, seg, n_ahead: int):
    """Where points lie relative to the route ahead of segment `seg`.

    points: f32[P, 2] m; route: Route; n_ahead: segments looked at. Returns (arc f32[P]: route
    arc length (m) of each point's projection onto the nearest of those segments, lateral
    f32[P]: its distance (m) from the route there).
    """
    idx = jnp.minimum(seg + jnp.arange(n_ahead), route.n - 2)  # i32[L]
    a = route.xy[idx]  # f32[L, 2]
    ab = route.xy[idx + 1] - a
    rel = points[:, None, :] - a[None]  # f32[P, L, 2]
    t = jnp.clip(jnp.sum(rel * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-9), 0.0, 1.0)
    off = rel - t[..., None] * ab
    d2 = jnp.sum(off * off, -1)  # f32[P, L]
    best = jnp.argmin(d2, axis=1)
    rows = jnp.arange(points.shape[0])
    arc = (idx[best].astype(jnp.float32) + t[rows, best]) * route.spacing_m
    return arc, jnp.sqrt(d2[rows, best])


def anyone_near(local, active, behind_m: float, near_m):
    """bool[]: an active pedestrian not further behind than `behind_m` (car frame, x forward)
    lies within `near_m` of the car's centre. local: f32[P, 2] m in the car frame."""
    behind = local[:, 0] < -behind_m
    return jnp.any(active & ~behind & (jnp.sum(local * local, -1) < near_m**2))


def cruise_action(speed, target):
    """i32[]: the throttle that holds `target` m/s: 3 well below, 2 just below, 1 at or above."""
    return jnp.where(speed < target - 0.5, 3, jnp.where(speed < target, 2, 1))


def guide_action(car, peds, route, vehicle, g: GuideParams | None = None):
    """i32[]: the creeping driver's action (0 full brake, 1 decelerate, 2, 3 accelerate).

    The corridor is the car's own path (the route ahead, so it bends with the turn), car half
    width + ``margin_m`` either side. car: crowdsim Vehicle; peds: Pedestrians (P slots);
    route: Route; vehicle: VehicleParams; g: default :class:`GuideParams`.
    """
    g = GuideParams() if g is None else g
    n_ahead = int(g.lookahead_m / float(ROUTE_SPACING_M)) + 4
    later_pos = peds.pos + g.predict_s * ped_lib.velocity(peds)
    n = peds.pos.shape[0]  # one projection for the positions now and predict_s later
    arc, lat = _along_route(jnp.concatenate([peds.pos, later_pos]), route, car.seg, n_ahead)
    arc_now, lat_now, lat_later = arc[:n], lat[:n], lat[n:]
    half_w = 0.5 * vehicle.width_m + g.margin_m
    front = 0.5 * vehicle.length_m + ped_lib.RADIUS_M
    ahead_m = arc_now - car.progress_m  # along the path from the car's centre
    # who can make it brake: with yield_kerb, not a walker that waits at the kerb for the car
    braking = peds.active & ~((peds.wait_s > 0.0) & ~peds.on_road) if g.yield_kerb else peds.active
    ahead = braking & (ahead_m > -0.5) & (ahead_m < g.lookahead_m)
    in_way = ahead & ((lat_now < half_w) | (lat_later < half_w))
    gap = jnp.min(jnp.where(in_way, ahead_m - front, jnp.inf), initial=jnp.inf)
    # Close in front of the bumper the car's own heading matters too: coming out of the turn
    # it points outside the route, and its front corner sweeps there.
    now, later = to_local(peds.pos, car.pos, car.yaw), to_local(later_pos, car.pos, car.yaw)
    close = braking & (now[:, 0] > -0.5) & (now[:, 0] < front + g.close_m)
    in_front = close & ((jnp.abs(now[:, 1]) < half_w) | (jnp.abs(later[:, 1]) < half_w))
    gap = jnp.minimum(gap, jnp.min(jnp.where(in_front, now[:, 0] - front, jnp.inf),
                                   initial=jnp.inf))
    near = anyone_near(now, peds.active, front, g.near_m)
    v = car.speed
    stopping = g.gap_m + v * v / (2.0 * 4.0) + v / 15.0
    target = jnp.minimum(jnp.where(near, g.creep, g.fast), route.advisory_speed[car.seg])
    return jnp.where(gap < stopping, 0, cruise_action(v, target)).astype(jnp.int32)


def env_guide(env_state, env_params, g: GuideParams | None = None):
    """i32[]: :func:`guide_action` for one intersection env state (plain or TrainingEnv's)."""
    inner = getattr(env_state, "inner", env_state)
    return guide_action(inner.car, inner.peds, env_params.route, env_params.sim.vehicle, g)
