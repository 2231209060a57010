"""Drivers: plain functions from what the car sees to one of the four discrete actions.

A driver is any callable ``driver(view: DriverInput) -> i32[]`` action index into
:data:`crowdsim.vehicle.ACTION_THROTTLE`. The rule-based time-to-collision driver below drives the
Monte Carlo runs by default; a learned policy plugs into the same place (it can build its grid
observation from the same :class:`DriverInput`). A driver that is a JAX pytree (a
``flax.struct.dataclass``, or a class registered with ``jax.tree_util``) has its array leaves
passed to the compiled engine as arguments, so drivers that differ only in those arrays (a
network's weights) share one compilation (:func:`crowdsim.rollout.driver_parts`); any other
driver is compiled into its program as a constant, once per driver object.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from crowdsim import pedestrians as ped_lib
from crowdsim.geometry import to_local
from crowdsim.pedestrians import Pedestrians
from crowdsim.vehicle import Route, Vehicle, VehicleParams

FULL_BRAKE, DECELERATE, ACCELERATE_1, ACCELERATE_2 = 0, 1, 2, 3


@struct.dataclass
class DriverInput:
    """Everything a driver may look at in one frame."""

    car: Vehicle
    route: Route
    peds: Pedestrians


Driver = Callable[[DriverInput], jax.Array]


@dataclass(frozen=True)
class RuleDriverParams:
    """Parameters of the time-to-collision rule (metres, seconds, m/s)."""

    cruise_speed: float = 8.0  # below the 10 m/s limit
    # Beyond the car's half width, each side. Less than the 0.75 m between the car's side (in
    # its lane centre) and the kerb: a walker standing at the kerb, waiting for the car to pass
    # (pedestrians.WalkerParams), is not in its way, or car and walker would wait for each other.
    corridor_margin_m: float = 0.5
    lookahead_m: float = 30.0
    predict_s: float = 1.0  # also look at where each pedestrian will be this much later
    ttc_brake_s: float = 2.0
    ttc_slow_s: float = 4.0
    standstill_gap_m: float = 2.0
    comfort_decel: float = 4.0  # m/s^2, for the stopping distance


def rule_based_action(
    view: DriverInput, params: RuleDriverParams, vehicle: VehicleParams
) -> jax.Array:
    """Cruise below the limit; brake for a pedestrian ahead within a time-to-collision threshold.

    A pedestrian is "ahead" when it lies, now or `predict_s` later, in a corridor in front of the
    car as wide as the car plus a margin on each side. Returns an i32[] action index.
    """
    car, peds = view.car, view.peds
    now = to_local(peds.pos, car.pos, car.yaw)
    later = to_local(peds.pos + params.predict_s * ped_lib.velocity(peds), car.pos, car.yaw)
    half_w = 0.5 * vehicle.width_m + params.corridor_margin_m
    front = 0.5 * vehicle.length_m + ped_lib.RADIUS_M
    in_way = peds.active & (now[:, 0] > 0.0) & (now[:, 0] < params.lookahead_m)
    in_way &= (jnp.abs(now[:, 1]) < half_w) | (jnp.abs(later[:, 1]) < half_w)
    gap = jnp.min(jnp.where(in_way, now[:, 0] - front, jnp.inf))
    v = car.speed
    ttc = gap / jnp.maximum(v, 0.1)
    stopping = params.standstill_gap_m + v * v / (2.0 * params.comfort_decel)
    brake = (gap < stopping) | (ttc < params.ttc_brake_s)
    slow = ttc < params.ttc_slow_s

    cruise = cruise_action(car, view.route, params)
    return jnp.where(brake, FULL_BRAKE, jnp.where(slow, DECELERATE, cruise)).astype(jnp.int32)


def cruise_action(car, route, params: RuleDriverParams):
    """The rule driver's action on an empty road (an integer array): up to its cruise speed,
    or the route's advisory speed where that is lower (the turns)."""
    v = car.speed
    target = jnp.minimum(params.cruise_speed, route.advisory_speed[car.seg])
    return jnp.where(
        v < target - 1.0, ACCELERATE_2, jnp.where(v < target, ACCELERATE_1, DECELERATE)
    )


def make_rule_based_driver(
    params: RuleDriverParams | None = None, vehicle: VehicleParams | None = None
) -> Driver:
    """The default driver as a plain ``DriverInput -> action`` function (hashable, jit-stable)."""
    return _RuleDriver(params or RuleDriverParams(), vehicle or VehicleParams())


@dataclass(frozen=True)
class _RuleDriver:
    params: RuleDriverParams
    vehicle: VehicleParams

    def __call__(self, view: DriverInput) -> jax.Array:
        return rule_based_action(view, self.params, self.vehicle)
