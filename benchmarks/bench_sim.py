"""Throughput of the Monte Carlo engine against the same model in plain NumPy. Not a test.

(a) The paper's full experiment: 147 traversals x 100 runs at 15 FPS with the rule-based driver.
    The first call includes compilation; the second (same key, everything compiled) is timed
    as the run; compile time = first - second. Throughput counts pedestrian-steps: active
    pedestrians x frames of unfinished traversals.
(b) crowdsim.numpy_baseline: one run at a time, vectorised over pedestrians, a Python loop over
    frames, from the same initial states, on a sample of the same traversals.

Run: .venv/bin/python benchmarks/bench_sim.py [--runs 100] [--numpy-runs 6] [--out FILE]
Targets (2-core CPU): >= 1e8 pedestrian-steps/s, full experiment < 60 s, >= 100x NumPy.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import crowdsim  # noqa: E402
from crowdsim import numpy_baseline, rollout  # noqa: E402
from crowdsim.atomic import write_text  # noqa: E402
from crowdsim.paths import check_or_exit, output_file


def machine() -> dict:
    return {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
    }


def bench_jax(town, n_runs: int) -> dict:
    grid = crowdsim.traversal_grid(town)
    key = jax.random.key(0)
    t0 = time.perf_counter()
    crowdsim.simulate_traversals(key, town, grid, n_runs)
    cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = crowdsim.simulate_traversals(key, town, grid, n_runs)
    warm = time.perf_counter() - t0
    steps = res.pedestrian_steps
    return {
        "traversals": len(grid), "runs": n_runs, "fps": res.fps,
        "first_call_s": cold, "run_s": warm, "compile_s": max(cold - warm, 0.0),
        "pedestrian_steps": steps, "pedestrian_steps_per_s": steps / warm,
        "mean_pedestrians": float(res.n_pedestrians.mean()),
        "mean_duration_s": float(res.duration_s.mean()),
        "stalled_runs": int(res.stalled.sum()),
    }, res


def bench_numpy(town, res, n_sample: int) -> dict:
    config = rollout.SimConfig()
    world = rollout.build_world(town, crowdsim.load_demand(), config)
    n_seconds = rollout.horizon_seconds(town, config)
    grid = res.grid
    rng = np.random.default_rng(0)
    picks = rng.choice(len(grid) * res.n_pedestrians.shape[1], n_sample, replace=False)
    steps, wall, agree = 0, 0.0, 0
    for flat in picks:
        t, r = divmod(int(flat), res.n_pedestrians.shape[1])
        key = rollout.run_keys(jax.random.key(0), np.array([t]), np.array([r]))[0]
        car, peds, scene = rollout.init_run(
            key, grid.path_idx[t], grid.day_idx[t], grid.time_idx[t], world
        )
        run = numpy_baseline.run_from(car, peds)
        np_route = {k: np.asarray(v) for k, v in dataclasses.asdict(scene.route).items()}
        t0 = time.perf_counter()
        out = numpy_baseline.run_traversal(
            run, np_route, np.asarray(world.points), np.asarray(world.n_points),
            np.asarray(world.roads), config, n_seconds,
        )
        wall += time.perf_counter() - t0
        steps += int(round(out["duration_s"] * config.fps)) * out["n_pedestrians"]
        agree += int(np.array_equal(out["near_counts"], res.near_counts[t, r]))
    return {"runs": n_sample, "run_s": wall, "pedestrian_steps": steps,
            "pedestrian_steps_per_s": steps / wall, "runs_identical_to_jax": agree}


def run(n_runs: int = 100, numpy_runs: int = 6) -> dict:
    """Both measurements, printed as they go; machine, figures, ratio and targets as a dict."""
    town = crowdsim.load_town()
    info = machine()
    print(f"bench_sim on {info['processor']}, {info['cpu_count']} CPUs, jax {info['jax']} "
          f"({info['backend']}: {', '.join(info['devices'])})")
    j, res = bench_jax(town, n_runs)
    print(f"(a) JAX engine: {j['traversals']} traversals x {j['runs']} runs at {j['fps']} FPS, "
          f"{j['mean_pedestrians']:.1f} pedestrians per run on average, "
          f"mean duration {j['mean_duration_s']:.1f} s, {j['stalled_runs']} stalled runs")
    print(f"    first call {j['first_call_s']:.1f} s = compile {j['compile_s']:.1f} s "
          f"+ run {j['run_s']:.1f} s")
    print(f"    {j['pedestrian_steps']:.3e} pedestrian-steps in {j['run_s']:.1f} s = "
          f"{j['pedestrian_steps_per_s']:.3e} pedestrian-steps/s")
    n = bench_numpy(town, res, numpy_runs)
    print(f"(b) NumPy baseline: {n['runs']} sampled runs, {n['pedestrian_steps']:.3e} "
          f"pedestrian-steps in {n['run_s']:.1f} s = {n['pedestrian_steps_per_s']:.3e} /s "
          f"({n['runs_identical_to_jax']}/{n['runs']} runs identical to the JAX engine)")
    ratio = j["pedestrian_steps_per_s"] / n["pedestrian_steps_per_s"]
    print(f"    ratio JAX / NumPy: {ratio:.1f}x")
    full = j["traversals"] == 147 and j["runs"] == 100
    targets = {
        "pedestrian_steps_per_s >= 1e8": j["pedestrian_steps_per_s"] >= 1e8,
        "full experiment (147 x 100) < 60 s": (j["run_s"] < 60.0) if full else None,
        "ratio >= 100x": ratio >= 100.0,
    }
    for name, ok in targets.items():
        verdict = "not measured (needs --runs 100)" if ok is None else ("MET" if ok else "MISSED")
        print(f"    target {name}: {verdict}")
    return {"machine": info, "jax": j, "numpy": n, "ratio": ratio, "targets": targets}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--numpy-runs", type=int, default=6)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_sim.json"))
    ap.add_argument("--one-device", action="store_true",
                    help="do not split the CPU into one JAX device per core")
    args = ap.parse_args()
    check_or_exit(output_file, "--out", args.out)  # before any measurement
    if not args.one_device:
        rollout.use_all_cpu_cores()
    doc = run(args.runs, args.numpy_runs)
    write_text(args.out, json.dumps(doc, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
