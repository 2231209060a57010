"""crowdsim: a pure-JAX 2D kinematic vehicle-and-pedestrian simulator.

The town and its pedestrians (:func:`load_town`, :func:`load_demand`), the Monte Carlo traversal
engine (:func:`traversal_grid`, :func:`simulate_traversals`) and the drivers that steer the car.
"""

from crowdsim.demand import DAYS, TIMES, Demand, DemandError, load_demand
from crowdsim.driver import DriverInput, RuleDriverParams, make_rule_based_driver
from crowdsim.rollout import (
    SimConfig,
    TraversalGrid,
    TraversalResult,
    simulate_traversals,
    traversal_grid,
)
from crowdsim.town import Town, TownError, load_town
from crowdsim.vehicle import ACTION_THROTTLE, VehicleParams

__all__ = [
    "ACTION_THROTTLE",
    "DAYS",
    "TIMES",
    "Demand",
    "DemandError",
    "DriverInput",
    "RuleDriverParams",
    "SimConfig",
    "Town",
    "TownError",
    "TraversalGrid",
    "TraversalResult",
    "VehicleParams",
    "load_demand",
    "load_town",
    "make_rule_based_driver",
    "simulate_traversals",
    "traversal_grid",
]

from crowdsim.env import EnvState, IntersectionEnv, make  # noqa: E402
from crowdsim.observation import Observation  # noqa: E402
from crowdsim.scenarios import SCENARIOS, EnvParams  # noqa: E402

__all__ += ["EnvParams", "EnvState", "IntersectionEnv", "Observation", "SCENARIOS", "make"]
