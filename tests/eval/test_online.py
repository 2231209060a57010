"""Online re-planning (eval/online.py): the fork, the planted-crowd decision, determinism, options.

The decision tests use a small town: two paths B and C share 30 m south from the start, then B
goes on south past landmark 1 and C turns east past landmark 2 (both seen from the fork);
landmark 3 lies on B far from the fork (not seen). Demand is zero, so every crowd is planted.
"""

import jax
import numpy as np
import pytest

import crowdsim
from bn import accident as acc
from crowdsim.demand import DAYS, TIMES, Demand
from crowdsim.rollout import SimConfig
from crowdsim.town import LANDMARK_KINDS, parse_town
from eval.config import ConfigError
from eval.loss import LifeLoss
from eval.online import OnlineConfig, decision_point, make_online_sim, shared_length
from eval.online_experiment import (
    OnlineExperimentConfig,
    config_from_args,
    describe,
    main,
    markdown_table,
)


def _landmark(lid, pos, xs, ys):
    pts = [[x, y] for x in xs for y in ys]
    return {"id": lid, "kind": "commercial", "position": pos, "max_pedestrians": 30,
            "spawn_points": pts}


MINI = {
    "name": "fork", "start": [0.0, 0.0], "end": [100.0, -100.0],
    "paths": {
        "B": {"waypoints": [[0.0, 0.0], [0.0, -100.0], [100.0, -100.0]]},
        "C": {"waypoints": [[0.0, 0.0], [0.0, -30.0], [100.0, -30.0], [100.0, -100.0]]},
    },
    "landmarks": [
        _landmark(1, [0.0, -65.0], [-5.5, 5.5], [-55.0, -60.0, -65.0, -70.0, -75.0]),
        _landmark(2, [55.0, -30.0], [45.0, 50.0, 55.0, 60.0, 65.0], [-35.5, -24.5]),
        _landmark(3, [60.0, -100.0], [50.0, 55.0, 60.0, 65.0, 70.0], [-105.5, -94.5]),
    ],
}
ZERO = Demand(profiles={k: np.zeros((len(DAYS), len(TIMES))) for k in LANDMARK_KINDS})
CROWD = 30
# Runs of one batch: no crowd; a crowd on the planned continuation (B, seen); on the other one
# (C, seen); on the planned one but beyond the sensors.
PLANTS = {"none": (-1, -1, -1), "current": (CROWD, 0, 0), "other": (0, CROWD, 0),
          "unseen": (0, 0, CROWD)}


@pytest.fixture(scope="module")
def mini():
    town = parse_town(MINI)
    online = OnlineConfig(forward_runs=2, sensing_radius_m=60.0, decide_before_m=15.0)
    sim = SimConfig(fps=5, horizon_factor=1.5)
    dp = decision_point(town, "B", online, sim)
    fn = make_online_sim(town, ZERO, dp, online=online, sim=sim, loss=LifeLoss())
    table = acc.accident_table(acc.load_accident_network(), dtype=np.float32)

    def run(seed):
        n = len(PLANTS)
        keys = jax.vmap(lambda r: jax.random.fold_in(jax.random.key(seed), r))(np.arange(n))
        z = np.zeros(n, np.int32)
        plant = np.array(list(PLANTS.values()), np.int32)
        out = fn(keys, z + 1, z + 3, z, z, z, plant, table)
        return {k: np.asarray(v) for k, v in out.items()}

    return town, dp, run, run(0)


def test_fork_of_the_mini_town(mini):
    town, dp, _, _ = mini
    assert dp.candidates == (0, 1)
    np.testing.assert_allclose(dp.fork_xy, (0.0, -30.0))
    assert dp.decide_at_m == pytest.approx(15.0)
    assert dp.observed == (0, 1)  # landmarks 1 and 2; landmark 3 is 92 m away


def test_switches_when_a_seen_crowd_blocks_the_plan(mini):
    _, _, _, out = mini
    i = list(PLANTS).index("current")
    assert out["decided"][i]
    assert out["chosen"][i] == 1
    assert out["estimate"][i, 1] < out["estimate"][i, 0]
    # The realised run on C meets no crowd; the plan would have driven through it.
    assert out["online_near"][i].sum() < out["offline_near"][i].sum()


@pytest.mark.parametrize("case", ["none", "other", "unseen"])
def test_keeps_the_plan_otherwise(mini, case):
    _, _, _, out = mini
    i = list(PLANTS).index(case)
    assert out["decided"][i]
    assert out["chosen"][i] == 0
    for name in ("near", "valid", "collisions", "duration_s"):
        np.testing.assert_array_equal(out[f"online_{name}"][i], out[f"offline_{name}"][i])


def test_same_key_same_decision(mini):
    _, _, run, out = mini
    again = run(0)
    for k in out:
        np.testing.assert_array_equal(out[k], again[k], err_msg=k)


def test_town05_fork_is_b_c_and_a_has_none():
    town = crowdsim.load_town()
    cfg = OnlineConfig()
    b = decision_point(town, "B", cfg)
    assert b.candidates == (1, 2)
    assert np.linalg.norm(np.array(b.fork_xy) - (-1.75, -1.75)) <= 0.5
    assert {town.landmarks[i].id for i in b.observed} == {2, 9}
    assert decision_point(town, "C", cfg).candidates == (2, 1)
    assert decision_point(town, "A", cfg).candidates == (0,)
    assert shared_length(town.path("A").waypoints, town.path("B").waypoints) == 0.0


@pytest.mark.parametrize("kwargs, option", [
    ({"forward_runs": 0}, "--forward-runs"),
    ({"hysteresis": 1.0}, "--hysteresis"),
    ({"sensing_radius_m": -1.0}, "--sensing-radius"),
    ({"decide_before_m": float("nan")}, "--decide-before"),
])
def test_online_config_names_the_bad_option(kwargs, option):
    with pytest.raises(ConfigError, match=option):
        OnlineConfig(**kwargs)


@pytest.mark.parametrize("argv, option", [
    (["--runs", "0"], "--runs"),
    (["--seed", "-1"], "--seed"),
    (["--day", "Funday"], "--day"),
    (["--time", "08:00"], "--time"),
    (["--weather", "snow"], "--weather"),
    (["--event-prob", "1.5"], "--event-prob"),
    (["--event-count", "-3"], "--event-count"),
    (["--offline-runs", "0"], "--offline-runs"),
    (["--forward-runs", "0"], "--forward-runs"),
    (["--hysteresis", "-0.1"], "--hysteresis"),
    (["--chunk-size", "0"], "--chunk-size"),
    (["--w1", "0"], "--w1"),
    (["--day", "Mon", "mon"], "--day"),
    (["--driver", "human"], "--driver"),
    (["--driver", "dqn", "--checkpoint", "/no/such.msgpack"], "--checkpoint"),
])
def test_cli_rejects_bad_options(argv, option):
    with pytest.raises(ConfigError, match=option):
        config_from_args(argv)


def test_main_fails_before_any_simulation(capsys, tmp_path):
    assert main(["--event-landmark", "99", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--event-landmark" in err and "99" in err
    assert not (tmp_path / "o").exists()


def test_cli_defaults_and_all():
    cfg = config_from_args([])
    assert cfg == OnlineExperimentConfig()
    every = config_from_args(["--day", "all", "--time", "all"])
    assert every.days == DAYS and every.times == TIMES


def test_table_lists_both_policies_of_each_scenario():
    pol = {"runs": 2, "risk_mean": 3e8, "risk_se": 1e7, "collisions": 1,
           "runs_with_collision": 1, "travel_time_s": 150.0, "stalled": 0, "switched": 1}
    diff = {"risk_mean": -1e8, "risk_se": 1e7, "switched_runs": 1,
            "risk_change_where_switched": -2e8, "switches_that_lowered_risk": 1}
    block = {"policies": {"offline": pol, "online": pol, "online_minus_offline": diff}}
    result = {"config": OnlineExperimentConfig().to_dict(), "events": 1,
              "scenarios": {"demand": block, "event": block}}
    table = markdown_table(result)
    assert table.count("| offline |") == 2 and table.count("| online |") == 2
    assert "| 300.0 ± 10.0 |" in table and "-200.0 per switched run, 1/1 lower" in table
    assert "forward runs per continuation" in describe(result)


def test_crowd_draw_does_not_depend_on_room_for_plants():
    from crowdsim.rollout import build_world
    from eval.online import _draw, _layout

    town, sim = crowdsim.load_town(), SimConfig()
    dp = decision_point(town, "B", OnlineConfig())
    world = build_world(town, crowdsim.load_demand(), sim)
    maxima = np.array([lm.max_pedestrians for lm in town.landmarks])
    roomy = maxima.copy()
    roomy[8] = 60
    plant = np.full(len(maxima), -1, np.int32)
    small, big = _layout(town, dp, maxima, sim), _layout(town, dp, roomy, sim)

    def draw(lay):  # jitted: op by op, the vmapped placement dispatches slowly
        return jax.jit(lambda k, w: _draw(k, lay, 4, 5, plant, w, maxima))(jax.random.key(3), world)

    a, b = draw(small), draw(big)
    keep = big.rank < maxima[big.group]
    assert len(big.group) == len(small.group) + 52 and not np.asarray(b.active)[~keep].any()
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y)[keep])


def test_split_over_four_host_devices_equals_one_device(mini, tmp_path):
    """make_online_sim(mesh=...) over 4 host CPU devices, each driving its own run in its own
    loops: every output of the mini town's four runs equals the one-device program's."""
    import os
    import subprocess
    import sys
    import textwrap

    expected = mini[3]
    script = textwrap.dedent(f"""
        import jax, numpy as np
        from jax.sharding import Mesh
        from bn import accident as acc
        from crowdsim.rollout import SimConfig
        from crowdsim.town import parse_town
        from eval.loss import LifeLoss
        from eval.online import OnlineConfig, decision_point, make_online_sim
        from tests.eval.test_online import MINI, PLANTS, ZERO
        assert jax.device_count() == 4
        town = parse_town(MINI)
        online = OnlineConfig(forward_runs=2, sensing_radius_m=60.0, decide_before_m=15.0)
        sim = SimConfig(fps=5, horizon_factor=1.5)
        dp = decision_point(town, "B", online, sim)
        mesh = Mesh(np.array(jax.devices()), ("runs",))
        fn = make_online_sim(town, ZERO, dp, online=online, sim=sim, loss=LifeLoss(),
                             mesh=mesh)
        table = acc.accident_table(acc.load_accident_network(), dtype=np.float32)
        n = len(PLANTS)
        keys = jax.vmap(lambda r: jax.random.fold_in(jax.random.key(0), r))(np.arange(n))
        z = np.zeros(n, np.int32)
        plant = np.array(list(PLANTS.values()), np.int32)
        out = fn(keys, z + 1, z + 3, z, z, z, plant, table)
        np.savez({str(tmp_path / "split.npz")!r}, **{{k: np.asarray(v) for k, v in out.items()}})
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    subprocess.run([sys.executable, "-c", script], check=True, env=env, timeout=600)
    split = np.load(tmp_path / "split.npz")
    assert set(split.files) == set(expected)
    for name, value in expected.items():
        assert np.array_equal(split[name], value), name
