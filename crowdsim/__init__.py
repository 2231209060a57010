"""crowdsim: a pure-JAX 2D kinematic vehicle-and-pedestrian simulator.

The town and its pedestrians (:func:`load_town`, :func:`load_demand`), the Monte Carlo traversal
engine (:func:`traversal_grid`, :func:`simulate_traversals`), the drivers that steer the car
(:func:`make_rule_based_driver`), and the controller's intersection env (:func:`make`,
``SCENARIOS``; a gymnax ``Environment``: ``env, params = crowdsim.make("intersection-3way")``).

Monte Carlo runs of every traversal (path x day x time) of the shipped town::

    import jax, crowdsim
    town = crowdsim.load_town(); grid = crowdsim.traversal_grid(town)   # 147 traversals
    res = crowdsim.simulate_traversals(jax.random.key(0), town, grid, n_runs=100)

On a CPU with several cores, call ``crowdsim.use_all_cpu_cores()`` first (before any JAX
computation): the runs are then split over one JAX device per core (a warning says so otherwise).
``res`` is a :class:`TraversalResult` of NumPy arrays over traversals x runs
(``res.collisions`` i32[T, R], ``res.near_counts`` i32[T, R, S] pedestrians near the car at
each second, ``res.duration_s``, ...), driven by the rule-based driver unless ``driver=`` names
another (e.g. the learned controller, ``train.driver.make_dqn_driver()``).
"""

from crowdsim.demand import DAYS, TIMES, Demand, DemandError, load_demand
from crowdsim.driver import DriverInput, RuleDriverParams, make_rule_based_driver
from crowdsim.rollout import (
    SimConfig,
    TraversalGrid,
    TraversalResult,
    simulate_traversals,
    traversal_grid,
    use_all_cpu_cores,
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
    "use_all_cpu_cores",
]

from crowdsim.observation import Observation  # noqa: E402
from crowdsim.scenarios import SCENARIOS, EnvParams  # noqa: E402

__all__ += ["EnvParams", "EnvState", "IntersectionEnv", "Observation", "SCENARIOS", "make"]

# The env is imported on first use: importing gymnax initialises JAX's backend (its bundled
# environments build arrays at import time), after which jax.distributed.initialize() refuses
# to start, so a plain `import crowdsim` must not import it.
_ENV_NAMES = ("EnvState", "IntersectionEnv", "make")


def __getattr__(name: str):
    if name in _ENV_NAMES:
        from crowdsim import env

        return getattr(env, name)
    raise AttributeError(f"module 'crowdsim' has no attribute {name!r}")
