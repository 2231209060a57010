"""A scripted creeping driver used only to guide exploration during training (privileged).

Why: uniformly random throttles brake on average, and a biased random driver drives into the
crowd, so neither shows the learner a crossing; Q-learning then settles on standing still
(see train/data/README.md). With ``TrainConfig.guide_prob = p`` an exploratory action is this
driver's with probability p (otherwise uniformly random), so the replay holds crossings that
the off-policy Double DQN target can learn from. The trained controller never sees what the
guide sees: it acts on the grid and its speed only.

The guide, with the defaults of :class:`GuideParams`, measured alone on the 250 evaluation
episodes of ``python -m train.evaluate`` (it reads the true state, so it is no baseline for the
grid-only controller): 3-way 83.2% collision-free / 60.8% success (22.4% time-outs), 4-way
94.0% / 81.6%. It drives at ``fast`` m/s (capped by the route's advisory speed) while nobody
is within ``near_m`` of the car, creeps at ``creep`` m/s otherwise, and brakes fully when a
pedestrian, now or ``predict_s`` later, is in the corridor ahead (car half width +
``margin_m``) closer than the stopping distance plus ``gap_m``.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from crowdsim import pedestrians as ped_lib
from crowdsim.geometry import to_local


@struct.dataclass
class GuideParams:
    """Creeping driver parameters (m/s, metres, seconds)."""

    creep: float = 3.0
    fast: float = 8.0
    near_m: float = 10.0
    margin_m: float = 0.5
    predict_s: float = 1.0
    gap_m: float = 1.0
    lookahead_m: float = 12.0


def guide_action(car, peds, route, vehicle, g: GuideParams | None = None):
    """i32[]: the creeping driver's action (0 full brake, 1 decelerate, 2, 3 accelerate).

    car: crowdsim Vehicle; peds: Pedestrians (P slots); route: Route; vehicle: VehicleParams;
    g: default :class:`GuideParams`.
    """
    g = GuideParams() if g is None else g
    now = to_local(peds.pos, car.pos, car.yaw)
    later = to_local(peds.pos + g.predict_s * ped_lib.velocity(peds), car.pos, car.yaw)
    half_w = 0.5 * vehicle.width_m + g.margin_m
    front = 0.5 * vehicle.length_m + ped_lib.RADIUS_M
    ahead = peds.active & (now[:, 0] > -0.5) & (now[:, 0] < g.lookahead_m)
    in_way = ahead & ((jnp.abs(now[:, 1]) < half_w) | (jnp.abs(later[:, 1]) < half_w))
    gap = jnp.min(jnp.where(in_way, now[:, 0] - front, jnp.inf), initial=jnp.inf)
    dist = jnp.sqrt(jnp.sum(now * now, axis=-1))
    near = jnp.any(peds.active & (dist < g.near_m))
    v = car.speed
    stopping = g.gap_m + v * v / (2.0 * 4.0) + v / 15.0
    target = jnp.minimum(jnp.where(near, g.creep, g.fast), route.advisory_speed[car.seg])
    cruise = jnp.where(v < target - 0.5, 3, jnp.where(v < target, 2, 1))
    return jnp.where(gap < stopping, 0, cruise).astype(jnp.int32)


def env_guide(env_state, env_params, g: GuideParams | None = None):
    """i32[]: :func:`guide_action` for one intersection env state (plain or TrainingEnv's)."""
    inner = getattr(env_state, "inner", env_state)
    return guide_action(inner.car, inner.peds, env_params.route, env_params.sim.vehicle, g)
