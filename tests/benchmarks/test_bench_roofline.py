"""benchmarks/bench_roofline.py: the network's FLOPs per decision against a hand count, and
the floor's arithmetic on figures made up by hand."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_roofline  # noqa: E402

import crowdsim  # noqa: E402
from train.controller import load_controller  # noqa: E402


def test_network_flops_are_the_small_networks_head_products_and_a_little_more():
    # Multiply-adds of the shipped `small` network's head, 2 FLOPs each: conv 3x3 stride 2 on
    # the 10 x 8 x 16 patch layer -> 5 x 4 x 32, FC (640 + speed) -> 128, 128 -> 4 outputs.
    # (The patch layer, 80 patches x (7 x 4 x 4) x 16 on the grid, the engine sums from the
    # pedestrians in view instead.)
    products = 2 * (20 * 144 * 32 + 641 * 128 + 128 * 4)
    assert products == 349_440
    flops = bench_roofline.network_flops(load_controller(None), batch=8)
    # the rest is elementwise (ReLUs of 1,280 + 640 + 128 values, biases) and what XLA's
    # rewrites of the compiled products add: a few percent
    assert products <= flops <= 1.05 * products


def test_the_floor_adds_the_frames_roofline_and_the_networks_arithmetic():
    town = crowdsim.load_town()
    rule = {"roofline": {"wall_s": 0.01}}  # 64 runs' second in 10 ms: 6,400 run-seconds/s
    controller = load_controller(None)
    flops = bench_roofline.network_flops(controller, batch=64)
    limits = {"flops_per_s": flops * 1e6,  # one decision in 1 us
              "cache_bytes_per_s": 64e9}
    # one frame of 64 runs: 64 MB at 64 GB/s = 1 ms (its FLOPs at the rate: less), so
    # 15.625 us per run-frame
    learned = {"work_per_call": {"decision": 64 * 15},
               "cost": {"decisions_per_second": 15,
                        "frame": {"flops": flops * 100, "bytes": 64e6}}}
    floor = bench_roofline.network_floor(controller, rule, learned, limits, 15, town,
                                         experiment_runs=100, mean_travel_s=200.0)
    run_second = 15 * 1e-6 + 15 * 1e-3 / 64
    assert floor["decisions_per_run_second_s"] == pytest.approx(15e-6)
    assert floor["frames_per_run_second_s"] == pytest.approx(15 * 1e-3 / 64)
    assert floor["learned_run_seconds_per_s_limit"] == pytest.approx(1 / run_second)
    assert floor["rule_run_seconds_per_s"] == pytest.approx(6_400)
    assert floor["learned_over_rule_limit"] == pytest.approx(1 / run_second / 6_400)
    # 100 runs x 200 s x 15 decisions x 1 us; at the speed limit the paths' mean length / 10
    assert floor["experiment_floor_s"]["given"] == pytest.approx(0.3)
    mean_length = sum(p.length_m for p in town.paths) / len(town.paths)
    assert floor["mean_travel_s"]["speed_limit"] == pytest.approx(mean_length / 10.0)
    assert floor["experiment_floor_s"]["speed_limit"] == pytest.approx(
        100 * mean_length / 10.0 * 15e-6)


def test_the_network_products_are_the_heads_dense_products_of_every_decision():
    import jax.numpy as jnp
    import numpy as np

    fn, (xs, ws), flops = bench_roofline.network_products(load_controller(None), batch=3,
                                                          decisions=2)
    # conv as im2col [3 x 20, 144] @ [144, 32], FC [3, 641] @ [641, 128], [3, 128] @ [128, 4]
    assert [x.shape for x in xs] == [(2, 60, 144), (2, 3, 641), (2, 3, 128)]
    assert [w.shape for w in ws] == [(144, 32), (641, 128), (128, 4)]
    assert flops == 2 * 3 * 349_440  # the hand count of the test above, per ego and decision
    out = fn(xs, ws)
    for x, w, y in zip(xs, ws, out):
        want = np.einsum("dmk,kn->dmn", np.asarray(x, np.float64), np.asarray(w, np.float64))
        np.testing.assert_allclose(np.asarray(y), want, rtol=1e-4, atol=1e-3)
    assert all(y.dtype == jnp.float32 for y in out)


def test_the_measured_floor_adds_a_still_drivers_second_and_the_products():
    # 64 runs: the rule driver's second 10 ms, the learned 30 ms, a driver deciding nothing
    # 8 ms on 1.5 cores, the network's products 6 ms on 2 cores (1.2e9 FLOP: 200 GFLOP/s)
    t = {"rule": 0.010, "learned": 0.030, "still": 0.008, "products": 0.006}
    cores = {"rule": 1.0, "learned": 1.0, "still": 1.5, "products": 2.0}
    f = bench_roofline.floor_from_times(t, cores, 1.2e9, runs=64, decisions=15, n_cores=2,
                                        travel={"given": 100.0}, experiment_runs=1000)
    assert f["learned_run_seconds_per_s_limit"] == pytest.approx(64 / 0.014)
    assert f["learned_over_rule_limit"] == pytest.approx(0.010 / 0.014)
    assert f["learned_over_rule"] == pytest.approx(1 / 3)
    assert f["products_flops_per_s"] == pytest.approx(2e11)
    # 0.7x: a second of 10 / 0.7 = 14.2857 ms, so the products in 6.2857 ms
    assert f["products_flops_per_s_for_0_7x"] == pytest.approx(1.2e9 / (0.010 / 0.7 - 0.008))
    # CPU time per run-second (8 x 1.5 + 6 x 2 = 24 ms for 64 runs) over 2 cores
    assert f["experiment_floor_s"]["given"] == pytest.approx(1000 * 100 * 0.024 / 64 / 2)
    slower = dict(t, still=0.0145)  # the still driver alone past 10 / 0.7 ms: never 0.7x
    assert bench_roofline.floor_from_times(slower, cores, 1.2e9, 64, 15, 2, {}, 1)[
        "products_flops_per_s_for_0_7x"] == float("inf")


def test_interleaved_min_calls_each_in_turn_and_keeps_its_least_time():
    order = []

    def call(name):
        def fn(x):
            order.append(name)
            return x
        return fn

    best = bench_roofline.interleaved_min({"a": (call("a"), (1,)), "b": (call("b"), (2,))},
                                          rounds=3)
    assert order == ["a", "b"] * 4  # one warm-up call each, then 3 rounds in turn
    assert set(best) == {"a", "b"} and all(0 <= v < float("inf") for v in best.values())
