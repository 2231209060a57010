"""The learned controller inside the Monte Carlo engine: decisions per second and their share of
the engine's time, in the town. Not a test.

Two measurements, in the same run, on this machine:

(a) the engine end to end: ``crowdsim.simulate_traversals`` of ``--runs`` runs of each of
    ``--traversals`` (default: A, B and C on Friday at 17:00, the crowded hour), once driven by
    the shipped learned controller and once by the rule driver (the baseline), each timed on a
    second call (compilation excluded); throughput in simulated run-seconds per second and,
    for the controller, decisions per second (15 / k per run-second, k its decision interval in
    frames: 1 for the shipped one, which decides at every 15 FPS frame).
    The controller runs a third time with its weights compiled into the program as constants
    (``WeightsAsConstants``: a plain function around the driver, so the engine cannot pass its
    weights as arguments): what passing them costs or saves.
(b) the two kernels of an engine second on the same states, on one device (one core): one
    batched controller decision (``DqnDriver``: grid-free, ``Controller.act_among``) and one
    batched frame step, on
    ``--batch`` runs of the first traversal (its most crowded run's pedestrian slots, as the
    engine compacts them), jitted, median of ``--repeats``. A run-second is 15 / k decisions and
    15 frames, so the decisions' share of the engine's time is (15 / k) t_decision / ((15 / k)
    t_decision + 15 t_frame). ``python -m eval`` spends nearly all its wall time in the engine
    (its report's stage times), so this is also about their share of the experiment.

Run: .venv/bin/python benchmarks/bench_engine_driver.py [--runs 256] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crowdsim.rollout import use_all_cpu_cores  # noqa: E402

use_all_cpu_cores()  # before JAX starts: one host device per core, as python -m eval runs

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from common import machine, median_time  # noqa: E402

TRAVERSALS = ("A Fri 17:00", "B Fri 17:00", "C Fri 17:00")


def engine_throughput(town, grid, runs: int, driver) -> dict:
    """Engine wall time of `runs` runs of every traversal of `grid` with `driver` (second
    call: compilation excluded) and the run-seconds it simulated."""
    import crowdsim

    crowdsim.simulate_traversals(jax.random.key(0), town, grid, runs, driver=driver)
    t0 = time.perf_counter()
    res = crowdsim.simulate_traversals(jax.random.key(0), town, grid, runs, driver=driver)
    wall = time.perf_counter() - t0
    run_seconds = int(res.valid.sum())
    return {"wall_s": wall, "run_seconds": run_seconds, "run_seconds_per_s": run_seconds / wall,
            "collisions": int(res.collisions.sum()), "runs": int(res.collisions.size)}


class WeightsAsConstants:
    """A driver as a plain callable (not a pytree): the engine compiles its weights in as
    constants, one program per driver object. Same decisions and interval as `driver`."""

    def __init__(self, driver):
        self.driver = driver
        self.frames_per_decision = driver.frames_per_decision

    def __call__(self, view):
        return self.driver(view)


def kernel_times(town, label: str, batch: int, repeats: int, driver) -> dict:
    """Median seconds of one batched decision and one batched frame step on `batch` fresh
    runs of traversal `label` ("A Fri 17:00"), pedestrians compacted as the engine does."""
    import crowdsim
    from crowdsim import rollout
    from crowdsim.demand import day_index, time_index
    from crowdsim.driver import DriverInput

    path, day, hour = label.split()
    config = rollout.SimConfig()
    world = rollout.build_world(town, crowdsim.load_demand(), config)
    p_i = town.path_names.index(path)
    keys = jax.random.split(jax.random.key(1), batch)
    car, peds, scene = jax.vmap(
        lambda k: rollout.init_run(k, p_i, day_index(day), time_index(hour), world))(keys)
    slots = rollout.slot_bucket(int(jnp.max(jnp.sum(peds.active, axis=-1))))
    peds = jax.vmap(lambda p: rollout.compact(p, slots))(peds)
    carry = jax.vmap(rollout.start_carry)(car, peds)
    decide = jax.jit(jax.vmap(lambda c, p, r: driver(DriverInput(car=c, route=r, peds=p))))
    frame = jax.jit(jax.vmap(lambda c, a, s: rollout.frame_step_with_action(c, a, s, config)))
    t_decision = median_time(decide, car, peds, scene.route, repeats=repeats)
    t_frame = median_time(frame, carry, jnp.zeros(batch, jnp.int32), scene, repeats=repeats)
    hold = driver.frames_per_decision
    per_second = (config.fps // hold) * t_decision + config.fps * t_frame
    return {"batch": batch, "pedestrian_slots": slots, "decision_s": t_decision,
            "frame_s": t_frame, "decisions_per_s": batch / t_decision,
            "decision_share": (config.fps // hold) * t_decision / per_second,
            "decisions_per_run_second": config.fps // hold}


def run(runs: int = 256, traversals=TRAVERSALS, batch: int = 512, repeats: int = 10,
        controller=None) -> dict:
    import crowdsim
    from eval.drivers import make_driver

    town = crowdsim.load_town()
    cells = [t.split() for t in traversals]
    grid = crowdsim.traversal_grid(town, paths=sorted({c[0] for c in cells}),
                                   days=sorted({c[1] for c in cells}),
                                   times=sorted({c[2] for c in cells}))
    dqn, rule = make_driver("dqn", controller), make_driver("rule")
    learned = engine_throughput(town, grid, runs, dqn)
    baseline = engine_throughput(town, grid, runs, rule)
    constants = engine_throughput(town, grid, runs, WeightsAsConstants(dqn))
    kernels = kernel_times(town, traversals[0], batch, repeats, dqn)
    learned["decisions_per_s"] = learned["run_seconds_per_s"] * kernels[
        "decisions_per_run_second"]
    return {
        "traversals": [grid.label(t) for t in range(len(grid))], "runs_per_traversal": runs,
        "learned": learned, "rule": baseline, "learned_weights_as_constants": constants,
        "ratio_constants_over_arguments": constants["run_seconds_per_s"]
        / learned["run_seconds_per_s"],
        "ratio_rule_over_learned": baseline["run_seconds_per_s"] / learned["run_seconds_per_s"],
        "kernels": kernels,
        "machine": machine(),
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=256, help="runs per traversal")
    ap.add_argument("--traversals", nargs="+", default=list(TRAVERSALS),
                    help='traversals as "A Fri 17:00" (every combination of their paths, '
                         "days and times is simulated)")
    ap.add_argument("--batch", type=int, default=512,
                    help="runs per kernel call in (b): the runs per device of a 1024-run chunk "
                         "on 2 devices")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--controller", help="a controller .msgpack (default: the shipped one)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    for name in ("runs", "batch", "repeats"):
        if getattr(args, name) < 1:
            ap.error(f"--{name}: must be a positive integer (got {getattr(args, name)})")
    r = run(args.runs, tuple(args.traversals), args.batch, args.repeats, args.controller)
    if args.json:
        print(json.dumps(r))
        return
    m, k = r["machine"], r["kernels"]
    print(f"machine: {m['cpu']}, {m['cores']} cores, jax {m['jax']}, devices {m['devices']}, "
          f"load average {m['load_average']}")
    print(f"(a) engine, {len(r['traversals'])} traversals x {r['runs_per_traversal']} runs "
          f"({', '.join(r['traversals'])}), compilation excluded:")
    for name, label in (("learned", "learned"), ("rule", "rule"),
                        ("learned_weights_as_constants", "learned, weights as constants")):
        x = r[name]
        print(f"    {label:<30} {x['wall_s']:7.1f} s for {x['run_seconds']:,} run-seconds: "
              f"{x['run_seconds_per_s']:9,.0f} run-seconds/s; {x['collisions']} collisions in "
              f"{x['runs']} runs")
    print(f"    learned controller decisions inside the engine: "
          f"{r['learned']['decisions_per_s']:,.0f} decisions/s; the rule driver's engine is "
          f"{r['ratio_rule_over_learned']:.2f}x faster per run-second; with the weights as "
          f"constants the learned engine runs {r['ratio_constants_over_arguments']:.3f}x as "
          f"fast as with them as arguments")
    print(f"(b) kernels on {k['batch']} runs of {r['traversals'][0]} ({k['pedestrian_slots']} "
          f"pedestrian slots): decision {1e3 * k['decision_s']:.2f} ms "
          f"({k['decisions_per_s']:,.0f} decisions/s), frame step {1e3 * k['frame_s']:.2f} ms;"
          f" decisions take {k['decision_share']:.0%} of an engine second "
          f"({k['decisions_per_run_second']} decisions + 15 frames)")


if __name__ == "__main__":
    main()
