"""The controller's conditional reward (Mokhtari & Wagner), with the published parameters.

The published flow chart switches on the distances of the ego's left and right bumpers to the
closest pedestrian; only its parameters are in text form. This module implements the following
reading of it, evaluated once per step, after the step, top to bottom, first match wins:

Inputs
    ``collided``   a pedestrian touches the ego body (box 4.5 m x 2.0 m vs pedestrian disc);
    ``d_left``, ``d_right``  distance (m) from the left / right end of the front bumper (the
                   ego-frame points (+L/2, +W/2) and (+L/2, -W/2)) to the centre of the closest
                   active pedestrian, capped at ``d2`` = 25 m (the sensing range: with nobody
                   within 25 m, or no pedestrian at all, both are 25 m);
    ``d``          min(d_left, d_right);
    ``v``, ``v_prev``  ego speed after and before the step (m/s);
    ``progress_m`` metres the ego advanced along its path towards the target this step (>= 0).

Chart
    1. ``collided``                         -> r5 = -5.0   collision (the episode terminates)
    2. ``v > v2`` (10 m/s)                  -> r3 = -0.25  speeding, whatever the distances
    3. ``d > d1`` (7 m, both bumpers clear) -> r1 * progress_m + r2 * v / v2
                                               free driving: r1 = 0.005 per metre advanced
                                               towards the target, r2 = 0.005 at the limit
    4. ``d <= d3`` (1 m) and ``v > 0``      -> r6 = -1.5   dangerously close while moving
    5. ``v < v_prev`` and ``v_prev > v1``   -> r4 = +0.25  slowing down near a pedestrian from
                                               more than walking pace (v1 = 1.5 m/s)
    6. ``v > v1`` and ``d <= d4`` (2 m)     -> r7 = -0.25  closing in: within 2 m, not slowing,
                                               faster than walking pace
    7. otherwise                            -> 0           near a pedestrian, slow or steady

Why this reading: far from everyone the reward "depends only on the distance to the target and
the velocity" (the published text); paying for the metres gained rather than for the remaining
distance makes the sum over an episode bounded by r1 x path length, so hovering short of the goal
earns nothing and the return is highest when the task is completed (no goal bonus is needed, as
published). Near pedestrians there is no progress reward; a stopped car earns 0 (neither r4
nor r6: a pedestrian walking past a car that waits is not the car's doing), so waiting is
neutral rather than a reward to be farmed until the time limit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from crowdsim.geometry import to_local


@struct.dataclass
class RewardParams:
    """The published reward parameters (metres, m/s, reward units per step)."""

    d1: float = 7.0  # m: both bumpers farther than this from everyone = free driving
    d2: float = 25.0  # m: sensing range; distances are capped here
    d3: float = 1.0  # m: dangerously close
    d4: float = 2.0  # m: closing in
    v1: float = 1.5  # m/s: walking pace
    v2: float = 10.0  # m/s: speed limit
    r1: float = 0.005  # per metre of progress towards the target (free driving)
    r2: float = 0.005  # at speed v2 (free driving), proportional to speed
    r3: float = -0.25  # speeding
    r4: float = 0.25  # slowing down near a pedestrian
    r5: float = -5.0  # collision
    r6: float = -1.5  # within d3
    r7: float = -0.25  # closing in within d4


def bumper_distances(car_pos, car_yaw, ped_pos, ped_active, length_m, width_m, cap_m):
    """(d_left f32[], d_right f32[]): front-bumper ends to the closest active pedestrian centre.

    car_pos f32[2] m, car_yaw f32[] rad, ped_pos f32[P, 2] m, ped_active bool[P]; the bumper ends
    are (+length/2, +width/2) and (+length/2, -width/2) in the ego frame. Capped at `cap_m`.
    """
    local = to_local(ped_pos, car_pos, car_yaw)
    dx = local[:, 0] - 0.5 * length_m

    def closest(y_end):
        dy = local[:, 1] - y_end
        dist = jnp.sqrt(dx * dx + dy * dy)
        return jnp.minimum(jnp.min(jnp.where(ped_active, dist, jnp.inf), initial=jnp.inf), cap_m)

    return closest(0.5 * width_m), closest(-0.5 * width_m)


def conditional_reward(
    collided, speed, prev_speed, d_left, d_right, progress_m, params: RewardParams
) -> jax.Array:
    """f32[] reward of one step under the chart in the module docstring (scalars or batched)."""
    p = params
    d = jnp.minimum(d_left, d_right)
    free = p.r1 * progress_m + p.r2 * speed / p.v2
    near = jnp.where(
        (d <= p.d3) & (speed > 0.0),
        p.r6,
        jnp.where(
            (speed < prev_speed) & (prev_speed > p.v1),
            p.r4,
            jnp.where((speed > p.v1) & (d <= p.d4), p.r7, 0.0),
        ),
    )
    free_or_near = jnp.where(d > p.d1, free, near)
    reward = jnp.where(collided, p.r5, jnp.where(speed > p.v2, p.r3, free_or_near))
    return reward.astype(jnp.float32)
