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
