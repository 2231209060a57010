"""The DQN driver in the Monte Carlo engine: its weights are arguments of the compiled engine,
not constants in it, so controllers of one network share one compilation and each still
drives with its own weights."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import struct

import crowdsim
from crowdsim import rollout
from train.controller import DATA_DIR
from train.driver import DqnDriver, make_dqn_driver

FIELDS = ("collisions", "duration_s", "stalled", "min_gap_m", "max_speed", "near_counts")


@pytest.fixture(scope="module")
def town():
    return crowdsim.load_town()


def _simulate(town, driver):
    grid = crowdsim.traversal_grid(town, paths=["A"], days=["Fri"], times=["17:00"])
    return crowdsim.simulate_traversals(jax.random.key(5), town, grid, 12, driver=driver,
                                        chunk_size=16)


def test_a_dqn_driver_is_a_pytree_of_its_weights_and_rebuilds_to_the_same_driver():
    driver = make_dqn_driver()
    leaves, treedef = jax.tree.flatten(driver)
    weights = jax.tree.leaves(driver.controller.params)
    assert len(leaves) == len(weights) == 8
    assert all(a is b for a, b in zip(leaves, weights))
    rebuilt = jax.tree.unflatten(treedef, leaves)
    assert isinstance(rebuilt, DqnDriver)
    assert rebuilt.obs_config == driver.obs_config
    assert np.array_equal(rebuilt.footprint, driver.footprint)
    assert rebuilt.frames_per_decision == driver.frames_per_decision
    assert rebuilt.controller.acting_meta() == driver.controller.acting_meta()
    assert rebuilt.controller.grid_config == driver.controller.grid_config


def test_controllers_of_one_network_share_a_structure_and_other_intervals_do_not():
    shipped, stage1 = make_dqn_driver(), make_dqn_driver(DATA_DIR / "stage1_controller.msgpack")
    assert rollout.driver_parts(shipped)[0] == rollout.driver_parts(stage1)[0]
    held = make_dqn_driver(decision_frames=3)
    assert rollout.driver_parts(held)[0] != rollout.driver_parts(shipped)[0]
    rule = crowdsim.make_rule_based_driver()
    assert rollout.driver_parts(rule) == (rule, [])
    assert rollout.rebuild_driver(rule, []) is rule
    leafless = _Leafless()  # a pytree driver with no leaves rebuilds to an equal driver
    assert rollout.rebuild_driver(*rollout.driver_parts(leafless)) == leafless


@struct.dataclass
class _Leafless:
    hold: int = struct.field(pytree_node=False, default=3)

    def __call__(self, view):
        return jax.numpy.int32(0)


def test_two_controllers_drive_with_their_own_weights_through_one_compiled_engine(town):
    """The stage-1 network alone in a freshly compiled program, then the shipped network and
    the stage-1 network again in that same program: nothing more is compiled, the second
    stage-1 simulation equals the first field for field, and the shipped network's runs
    differ from them (the program reads the weights it is given, not those it was compiled
    with)."""
    shipped, stage1 = make_dqn_driver(), make_dqn_driver(DATA_DIR / "stage1_controller.msgpack")
    rollout._compiled_advance.cache_clear()
    alone = _simulate(town, stage1)
    shard = rollout._run_sharding()  # the engine's mesh, as simulate_traversals finds it
    compiled = rollout._compiled_advance(rollout.driver_parts(shipped)[0], crowdsim.SimConfig(),
                                         None if shard is None else shard.mesh)
    first = _simulate(town, shipped)
    programs = compiled._cache_size()
    assert programs >= 1
    again = _simulate(town, stage1)
    assert compiled._cache_size() == programs  # the second controller compiled nothing
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(again, name), getattr(alone, name), err_msg=name)
    assert not np.array_equal(first.duration_s, again.duration_s)
