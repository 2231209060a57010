import dataclasses
import functools
import os
import subprocess
import sys
import textwrap
import warnings

import jax
import numpy as np
import pytest

import crowdsim
from crowdsim import numpy_baseline, rollout

FIELDS = ("near_counts", "valid", "collisions", "duration_s", "stalled", "min_gap_m",
          "max_speed", "n_pedestrians")


@pytest.fixture(scope="module")
def town():
    return crowdsim.load_town()


@pytest.fixture(scope="module")
def small(town):
    grid = crowdsim.traversal_grid(town, days=["Mon", "Sat"], times=["09:00", "19:00"])
    res = crowdsim.simulate_traversals(jax.random.key(0), town, grid, n_runs=6, chunk_size=64)
    return grid, res


def test_grid_is_the_papers_147_traversals(town):
    grid = crowdsim.traversal_grid(town)
    assert len(grid) == 147
    assert grid.label(0) == "A Mon 07:00" and grid.label(146) == "C Sun 19:00"
    combos = set(zip(grid.path_idx, grid.day_idx, grid.time_idx))
    assert len(combos) == 147


def test_result_shapes_and_invariants(small):
    grid, res = small
    T, R = len(grid), 6
    S = res.near_counts.shape[2]
    assert res.near_counts.shape == res.valid.shape == (T, R, S)
    assert res.collisions.shape == res.duration_s.shape == (T, R)
    # valid seconds are a prefix whose length is the duration rounded up.
    n_valid = res.valid.sum(-1)
    assert np.array_equal(n_valid, np.ceil(res.duration_s - 1e-4).astype(int))
    for t in range(T):
        for r in range(R):
            v = res.valid[t, r]
            assert v[: n_valid[t, r]].all() and not v[n_valid[t, r]:].any()
    assert np.all(res.near_counts[~res.valid] == 0)
    assert np.all(res.near_counts.max(-1) <= res.n_pedestrians)
    assert not res.stalled.all()
    assert np.all(res.duration_s[~res.stalled] > 40.0)  # > free-flow time of any path / 15 m/s


def test_crowds_follow_the_day_and_time(small):
    grid, res = small
    near = (res.near_counts * res.valid).sum(-1).mean(-1)
    label = {grid.label(t): near[t] for t in range(len(grid))}
    # Saturday 19:00 (mall surge) exceeds Saturday 09:00 on the mall paths.
    assert label["A Sat 19:00"] > 2 * label["A Sat 09:00"]
    assert label["C Sat 19:00"] > 2 * label["C Sat 09:00"]


def test_same_key_same_result_and_other_key_differs(town, small):
    grid, res = small
    again = crowdsim.simulate_traversals(jax.random.key(0), town, grid, n_runs=6, chunk_size=64)
    for f in FIELDS:
        assert np.array_equal(getattr(res, f), getattr(again, f)), f
    other = crowdsim.simulate_traversals(jax.random.key(1), town, grid, n_runs=6, chunk_size=64)
    assert not np.array_equal(res.near_counts, other.near_counts)


def test_result_does_not_depend_on_chunk_size(town, small):
    grid, res = small
    for size in (32, 500):
        other = crowdsim.simulate_traversals(
            jax.random.key(0), town, grid, n_runs=6, chunk_size=size
        )
        for f in FIELDS:
            assert np.array_equal(getattr(res, f), getattr(other, f)), (size, f)


def test_fewer_runs_are_a_prefix_of_more_runs(town, small):
    grid, res = small
    few = crowdsim.simulate_traversals(jax.random.key(0), town, grid, n_runs=3, chunk_size=64)
    assert np.array_equal(few.near_counts, res.near_counts[:, :3])


def test_bad_arguments_fail_before_any_work(town):
    grid = crowdsim.traversal_grid(town, days=["Mon"], times=["07:00"])
    with pytest.raises(ValueError, match="n_runs"):
        crowdsim.simulate_traversals(jax.random.key(0), town, grid, n_runs=0)
    with pytest.raises(ValueError, match="chunk_size"):
        crowdsim.simulate_traversals(jax.random.key(0), town, grid, chunk_size=-3)
    with pytest.raises(crowdsim.TownError, match="'D'"):
        crowdsim.traversal_grid(town, paths=["D"])
    with pytest.raises(crowdsim.DemandError, match="Caturday"):
        crowdsim.traversal_grid(town, days=["Caturday"])
    with pytest.raises(ValueError, match="SimConfig.fps"):
        rollout.SimConfig(fps=0)


def test_numpy_baseline_agrees_with_the_jax_engine(town):
    """Same initial state, same model: the plain NumPy loop and JAX give the same run."""
    config = rollout.SimConfig()
    demand = crowdsim.load_demand()
    world = rollout.build_world(town, demand, config)
    n_seconds = 40
    grid = crowdsim.traversal_grid(town, paths=["A"], days=["Mon"], times=["17:00"])
    key = rollout.run_keys(jax.random.key(3), np.array([0]), np.array([0]))[0]
    # jitted: one program rather than one per jnp op
    car, peds, scene = jax.jit(rollout.init_run, static_argnums=(1, 2, 3))(key, 0, 0, 5, world)
    n_slots = rollout.slot_bucket(int(np.asarray(peds.active).sum()))
    jax_out = jax.jit(
        lambda k: rollout.simulate_one(
            k, 0, 0, 5, world, driver=crowdsim.make_rule_based_driver(), config=config,
            n_seconds=n_seconds, n_slots=n_slots,
        )
    )(key)
    np_route = {k: np.asarray(v) for k, v in dataclasses.asdict(scene.route).items()}
    run = numpy_baseline.run_from(car, peds)
    np_out = numpy_baseline.run_traversal(
        run, np_route, np.asarray(world.points), np.asarray(world.n_points),
        np.asarray(world.roads), config, n_seconds,
    )
    assert grid.label(0) == "A Mon 17:00"
    assert np.array_equal(np_out["near_counts"], np.asarray(jax_out["near_counts"]))
    assert np.array_equal(np_out["valid"], np.asarray(jax_out["valid"]))
    assert np_out["collisions"] == int(jax_out["collisions"])
    assert np.isclose(np_out["min_gap_m"], float(jax_out["min_gap_m"]), atol=1e-3)
    assert np.isclose(np_out["max_speed"], float(jax_out["max_speed"]), atol=1e-3)


def test_batched_engine_equals_one_run_at_a_time(town, small):
    """Lockstep lanes, straggler hand-off and slot compaction change no result."""
    grid, res = small
    config = rollout.SimConfig()
    world = rollout.build_world(town, crowdsim.load_demand(), config)
    n_seconds = rollout.horizon_seconds(town, config)
    driver = crowdsim.make_rule_based_driver()
    one = jax.jit(
        lambda k, p, d, t: rollout.simulate_one(
            k, p, d, t, world, driver=driver, config=config, n_seconds=n_seconds, n_slots=288
        )
    )
    for t, r in [(0, 0), (5, 3), (11, 5)]:
        key = rollout.run_keys(jax.random.key(0), np.array([t]), np.array([r]))[0]
        out = one(key, grid.path_idx[t], grid.day_idx[t], grid.time_idx[t])
        for f in FIELDS:
            assert np.array_equal(np.asarray(out[f]), getattr(res, f)[t, r]), (t, r, f)


def test_sharded_over_four_host_devices_equals_one_device(small, tmp_path):
    """The run axis split over 4 host CPU devices gives bit-identical results."""
    _, res = small
    script = textwrap.dedent(f"""
        import jax, numpy as np, crowdsim
        assert jax.device_count() == 4
        town = crowdsim.load_town()
        grid = crowdsim.traversal_grid(town, days=["Mon", "Sat"], times=["09:00", "19:00"])
        res = crowdsim.simulate_traversals(jax.random.key(0), town, grid, n_runs=6,
                                           chunk_size=64)
        np.savez({str(tmp_path / "sharded.npz")!r}, **{{f: getattr(res, f) for f in {FIELDS!r}}})
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    subprocess.run([sys.executable, "-c", script], check=True, env=env, timeout=600)
    sharded = np.load(tmp_path / "sharded.npz")
    for f in FIELDS:
        assert np.array_equal(sharded[f], getattr(res, f)), f


class _HeldDriver:
    """The rule driver deciding only every `frames_per_decision` frames (hashable)."""

    def __init__(self, frames_per_decision):
        self.frames_per_decision = frames_per_decision
        self.rule = crowdsim.make_rule_based_driver()

    def __call__(self, view):
        return self.rule(view)


def test_a_decision_interval_holds_each_action_for_its_frames(town):
    """With frames_per_decision = 3 the engine equals a hand-written loop that decides on
    frames 0, 3, 6, ... and holds the action; it differs from deciding every frame."""
    config = rollout.SimConfig()
    world = rollout.build_world(town, crowdsim.load_demand(), config)
    held = _HeldDriver(3)
    key = rollout.run_keys(jax.random.key(4), np.array([0]), np.array([0]))[0]
    # The set-up jitted: one program each rather than one per jnp op.
    car, peds, scene = jax.jit(rollout.init_run, static_argnums=(1, 2, 3))(
        key, 0, 4, 5, world)  # A Fri 17:00: crowds
    init_lane = jax.jit(functools.partial(rollout._init_lane, n_slots=288, n_seconds=400),
                        static_argnums=(1, 2, 3))
    lane = init_lane(key, 0, 4, 5, world)
    engine = jax.jit(lambda ln: rollout._lane_second(ln, world, driver=held, config=config))
    step = jax.jit(lambda c, a: rollout.frame_step_with_action(c, a, scene, config))
    decide = jax.jit(
        lambda c: held(crowdsim.DriverInput(car=c.car, route=scene.route, peds=c.peds)))
    carry = lane.carry
    for _ in range(4):  # four seconds
        lane = engine(lane)
        for frame in range(config.fps):
            if frame % 3 == 0:
                action = decide(carry)
            carry = step(carry, action)
    for a, b in zip(jax.tree.leaves(lane.carry), jax.tree.leaves(carry)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    every = jax.jit(lambda ln: rollout._lane_second(
        ln, world, driver=crowdsim.make_rule_based_driver(), config=config))
    lane1 = init_lane(key, 0, 4, 5, world)
    for _ in range(4):
        lane1 = every(lane1)
    assert not np.array_equal(np.asarray(lane1.carry.car.pos), np.asarray(lane.carry.car.pos))
    with pytest.raises(ValueError, match="frames_per_decision"):
        rollout.frames_per_decision(_HeldDriver(4), config)


def test_one_cpu_device_on_a_multicore_machine_is_warned_about_once(monkeypatch):
    monkeypatch.setattr(rollout, "_warned_one_device", False)
    monkeypatch.setattr(rollout.os, "cpu_count", lambda: 4)
    cpu = jax.local_devices()[:1]
    assert cpu[0].platform == "cpu"
    with pytest.warns(RuntimeWarning, match=r"use_all_cpu_cores\(\).*device_count=4"):
        rollout._warn_if_one_cpu_device(cpu)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rollout._warn_if_one_cpu_device(cpu)  # once only
        monkeypatch.setattr(rollout, "_warned_one_device", False)
        rollout._warn_if_one_cpu_device(cpu * 2)  # several devices: nothing to say
