"""Controller decisions per second on a batch of egos, grid construction included. Not a test.

A decision is one Q-network evaluation and its argmax for one ego among its pedestrians, from
the raw state (car and pedestrian positions and velocities), so building what the network
reads is part of it. Two ways, timed in the same run on the same batch:

(a) baseline: build each ego's grid (``crowdsim.observation.observe``) and apply the network to
    the batch of grids (``Controller.act``), what a plain user of the env would write;
(b) engine: ``Controller.act_among``, which for the ``small`` network sums its patch layer from
    the pedestrians in view (``train.networks.small_q_from_pages``) and never builds the grid.

The batch: ``--batch`` egos of the 3-way intersection after ``--frames`` frames of random
throttle (so cars are among pedestrians). Both are jitted, timed after compilation, median of
``--repeats``. The two must pick the same actions (printed).

Run: .venv/bin/python benchmarks/bench_controller.py [--batch 1024] [--controller PATH]
Target: (b) >= 50,000 decisions/s at batch 1024 on this 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from common import machine, median_time  # noqa: E402

TARGET = 50_000


def batch_of_states(n: int, frames: int, grid_config, seed: int = 0):
    """(cars, peds) of `n` 3-way intersection episodes after `frames` frames of random
    throttle among the three non-braking actions (batched pytrees)."""
    import crowdsim

    env, params = crowdsim.make("intersection-3way", obs=grid_config)
    keys = jax.random.split(jax.random.key(seed), n)
    _, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    for i in range(frames):
        action = jax.random.randint(jax.random.fold_in(jax.random.key(seed + 1), i), (n,), 1, 4)
        _, state, *_ = step(keys, state, action, params)
    return state.car, state.peds, params.sim.vehicle


def run(batch: int = 1024, frames: int = 150, repeats: int = 20, controller=None) -> dict:
    from crowdsim.observation import footprint_mask, observe
    from train.controller import load_controller

    ctrl = load_controller(controller)
    config = ctrl.grid_config
    cars, peds, vehicle = batch_of_states(batch, frames, config)
    footprint = footprint_mask(config, vehicle.length_m, vehicle.width_m)

    @jax.jit
    def baseline(cars, peds):
        grids = jax.vmap(lambda c, p: observe(c, p, config, footprint))(cars, peds)
        return ctrl.act(grids)

    @jax.jit
    def engine(cars, peds):
        return jax.vmap(lambda c, p: ctrl.act_among(c, p, footprint))(cars, peds)

    same = float(np.mean(np.asarray(baseline(cars, peds)) == np.asarray(engine(cars, peds))))
    t_base = median_time(baseline, cars, peds, repeats=repeats)
    t_engine = median_time(engine, cars, peds, repeats=repeats)
    grids = jax.vmap(lambda c, p: observe(c, p, config, footprint))(cars, peds)
    in_roi = float(jnp.mean(jnp.sum(grids.grid[:, 1] != 0, axis=(1, 2))))
    return {
        "batch": batch, "network": ctrl.network_name, "grid": list(config.shape),
        "pedestrian_slots": int(peds.pos.shape[1]),
        "mean_pedestrians_in_grid": in_roi,
        "baseline_decisions_per_s": batch / t_base,
        "engine_decisions_per_s": batch / t_engine,
        "ratio": t_base / t_engine,
        "same_actions": same,
        "target_decisions_per_s": TARGET,
        "target_met": batch / t_engine >= TARGET,
        "machine": machine(),
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--controller", help="a controller .msgpack (default: the shipped one)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    r = run(args.batch, args.frames, args.repeats, args.controller)
    if args.json:
        print(json.dumps(r))
        return
    m = r["machine"]
    print(f"machine: {m['cpu']}, {m['cores']} cores, jax {m['jax']}, devices {m['devices']}, "
          f"load average {m['load_average']}")
    print(f"batch {r['batch']} egos, {r['network']} network on the {r['grid']} grid, "
          f"{r['pedestrian_slots']} pedestrian slots, {r['mean_pedestrians_in_grid']:.2f} "
          f"pedestrians in each grid on average")
    print(f"  (a) grid + network:         {r['baseline_decisions_per_s']:12,.0f} decisions/s")
    print(f"  (b) engine (act_among):     {r['engine_decisions_per_s']:12,.0f} decisions/s  "
          f"({r['ratio']:.2f}x (a); same actions in {100 * r['same_actions']:.1f}%)")
    print(f"  target >= {TARGET:,} decisions/s: {'met' if r['target_met'] else 'MISSED'}")


if __name__ == "__main__":
    main()
