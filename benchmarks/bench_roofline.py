"""This machine's roofline for the Monte Carlo engine, and the fraction of it the engine reaches.
Not a test.

What it measures, in one run, on one JAX device (the engine gives each device its own share of
the runs, so this is the limit per device):

1. The engine's per-second program, exactly as ``crowdsim.simulate_traversals`` runs it: the
   body of the engine's while loop (``rollout._advance``), i.e. ``rollout._lane_second`` vmapped
   over a batch of lanes, which samples the second and plays ``fps`` frames
   (``rollout.play_second``: a scan over decisions, each a scan over the frames its action is
   held). The lanes are ``--runs`` fresh runs of one traversal (default A Fri 17:00), their
   pedestrians compacted to the engine's slot bucket. Once with the rule driver, once with the
   shipped learned controller (``train.driver.make_dqn_driver``).
2. Its cost from XLA (``compiled.cost_analysis()``: flops, bytes accessed) and the fusions of its
   optimised HLO (each fusion is one pass over its operands). XLA's cost analysis counts the
   body of a while loop once, whatever its trip count (checked here on a toy scan), so the frame
   loop's cost is scaled up: a frame step and a decision are compiled on their own (vmapped, as
   in the loop) and the missing fps - 1 frames and decisions - 1 decisions are added. The
   fusions are counted executed per second, each while body times its known trip count.
   Costs are per pedestrian-step (fps x the active pedestrians of all runs, as bench_sim counts
   them) and, for the learned driver, per decision (runs x decisions per second).
3. This machine's limits, measured in the same run: memory bandwidth (NumPy copy, bytes read +
   written per second, median of ``--repeats``) for an array far larger than the caches and for
   one the size of the step's state, and the float32 matmul rate (jitted 1024 x 1024 ``jnp.dot``).
   Roofline: pedestrian-steps/s <= min(matmul FLOP/s / FLOPs per pedestrian-step,
   bandwidth / bytes per pedestrian-step); likewise decisions/s. XLA's "bytes accessed" counts
   every operand and result of every pass; a small batch's state fits in the caches, so the
   DRAM roofline is then no ceiling (the engine may exceed it) and the in-cache one is the
   relevant one. The cores each measurement keeps busy are printed (CPU s / wall s): a matmul
   may use several threads where the step uses one.
4. The compiled step's median wall time (``common.median_time``) and the pedestrian-steps/s and
   decisions/s it reaches, as a fraction of that limit (the fraction does not depend on what is
   counted as a step: both sides divide the same work).
5. The learned driver's floor: a decision of the controller's Q-network costs a fixed number of
   FLOPs (XLA's cost of the ``small`` network's head on its patch layer, which the engine sums
   from the pedestrians in view, or of ``network.apply`` on the grid), and the engine makes
   ``fps / decision_frames`` decisions per run-second (15 for the shipped controller, which
   decides at every frame). At the matmul rate, plus each frame at its own roofline time, that
   bounds the learned engine's run-seconds/s (printed against the rule driver's, measured
   here) and the time the network's arithmetic alone needs for ``--experiment-runs`` runs,
   at the town's speed limit (no run can be shorter) and at ``--mean-travel-s`` if given.
6. The learned driver's floor as this machine runs the frames now: a learned run-second holds
   at least the engine second of a driver that decides nothing (its frames and the second's
   samples) plus the network's own dense products for its decisions (the heads' conv as its
   im2col product and two FC layers, at XLA's matmul speed for those shapes, each decision's
   inputs its own), whatever else a decision costs. The rule and learned drivers' seconds,
   the still driver's and the products are timed in turn, least of the rounds, so that they
   see the same drift of a shared machine. Printed: the bound on the learned engine's
   run-seconds/s against the rule driver's (a faster frame step lowers it: both seconds lose
   the same frames), the products' speed at which it would reach 0.7x, and the least engine
   time of the experiment's runs on this machine's cores.

Run: .venv/bin/python benchmarks/bench_roofline.py [--runs 64] [--repeats 5]
     [--experiment-runs 14700] [--mean-travel-s S] [--out FILE]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import re
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from common import machine, matmul_rate, median_time  # noqa: E402

import crowdsim  # noqa: E402
from crowdsim import rollout  # noqa: E402
from crowdsim.atomic import write_text  # noqa: E402
from crowdsim.demand import day_index, time_index  # noqa: E402
from crowdsim.driver import DriverInput  # noqa: E402
from crowdsim.paths import check_or_exit, output_file  # noqa: E402

MIB = 1 << 20


# ---------------------------------------------------------------- the engine's per-second step


def fresh_lanes(town, world, config, label: str, runs: int):
    """`runs` lanes (``rollout._Lane``, leading axis [runs]) of traversal `label` ("A Fri
    17:00") as the engine starts them: its per-run keys (traversal 0 of a one-traversal grid),
    pedestrians compacted to ``slot_bucket`` of the most crowded run. Returns (lanes, slots)."""
    path, day, hour = label.split()
    idx = np.zeros(runs, np.int32)
    args = (rollout.run_keys(jax.random.key(0), idx, np.arange(runs)),
            idx + town.path_names.index(path), idx + day_index(day), idx + time_index(hour),
            world)
    slots = rollout.slot_bucket(int(np.max(rollout._count_active(*args))))
    init = jax.vmap(functools.partial(rollout._init_lane, n_slots=slots,
                                      n_seconds=rollout.horizon_seconds(town, config)),
                    in_axes=rollout._RUN_AXES)
    return jax.jit(init)(*args), slots


def second_step(driver, config):
    """The engine's while-loop body: one simulated second of every lane, (lanes, world) ->
    lanes (``rollout._advance``'s ``step``)."""
    return jax.vmap(functools.partial(rollout._lane_second, driver=driver, config=config),
                    in_axes=(0, None))


def decision_step(driver):
    """One decision of every lane alone, as the frame loop makes it: (lanes, world) -> i32[runs]
    actions."""
    def one(lane, world):
        route = world.scene(lane.path_i).route
        return driver(DriverInput(car=lane.carry.car, route=route, peds=lane.carry.peds))

    return jax.vmap(one, in_axes=(0, None))


def frame_step(config):
    """One frame of every lane alone with given actions, as the frame loop steps it:
    (lanes, actions i32[runs], world) -> carries."""
    def one(lane, action, world):
        return rollout.frame_step_with_action(lane.carry, action, world.scene(lane.path_i),
                                              config)

    return jax.vmap(one, in_axes=(0, 0, None))


# ---------------------------------------------------------------- what XLA says it costs


def xla_cost(compiled) -> dict:
    """{'flops', 'bytes', 'transcendentals'} of a compiled program (cost_analysis() is a dict
    or, in some jax versions, a list of one dict per program); each while body counted once."""
    cost = compiled.cost_analysis()
    cost = (cost[0] if cost else {}) if isinstance(cost, (list, tuple)) else (cost or {})
    return {"flops": float(cost.get("flops", 0.0)),
            "bytes": float(cost.get("bytes accessed", 0.0)),
            "transcendentals": float(cost.get("transcendentals", 0.0))}


def while_counted_once() -> bool:
    """Whether XLA's cost analysis counts a while body once rather than per iteration: the
    flops of a toy scan of 2 and of 8 steps are the same."""
    def flops(n):
        def f(x):
            return jax.lax.scan(lambda c, _: (jnp.sin(c) * 2.0 + 1.0, None), x, None,
                                length=n)[0]
        return xla_cost(jax.jit(f).lower(jnp.ones(1000, jnp.float32)).compile())["flops"]

    return flops(2) == flops(8)


_HEADER = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s*\(.*\{\s*$")
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?[\w.\-]+ = .*? ([a-z][a-z0-9\-]*)\(")
_TRIVIAL = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "while",
            "conditional", "call", "after-all", "partition-id", "replica-id"}


def hlo_kernels(text: str) -> dict:
    """Kernels of an optimised HLO module (``compiled.as_text()``).

    Returns {'fusions_in_text': fusion instructions written in the module, 'fusions_per_call':
    fusions executed per call (each while body and condition times its known trip count, the
    costliest branch of a conditional), 'other_ops_per_call': likewise the unfused non-trivial
    ops (sort, dot, copy, custom-call, ...), 'while_loops': [(trip count, fusions per
    iteration of the body)], 'unknown_trip_counts': loops counted once}.
    """
    comps, entry, name = {}, None, None
    for line in text.splitlines():
        head = _HEADER.match(line)
        if head and not line.startswith(" "):
            name = head.group(1)
            comps[name] = []
            entry = name if line.startswith("ENTRY") else entry
        elif name is not None and line.strip() == "}":
            name = None
        elif name is not None:
            comps[name].append(line)
    fused = {c for lines in comps.values() for ln in lines
             for c in re.findall(r"calls=%?([\w.\-]+)", ln)}
    loops, unknown = [], [0]

    @functools.cache
    def count(comp: str) -> tuple[int, int]:
        fusions = others = 0
        for ln in comps.get(comp, []):
            m = _INSTR.match(ln)
            op = m.group(1) if m else None
            if op == "fusion":
                fusions += 1
            elif op == "while":
                trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', ln)
                n = int(trip.group(1)) if trip else 1
                unknown[0] += trip is None
                body = re.search(r"body=%?([\w.\-]+)", ln).group(1)
                cond = re.search(r"condition=%?([\w.\-]+)", ln).group(1)
                fb, ob = count(body)
                fc, oc = count(cond)
                loops.append((n, fb))
                fusions, others = fusions + n * (fb + fc), others + n * (ob + oc)
            elif op in ("conditional", "call"):
                names = re.findall(r"(?:branch_computations=\{|true_computation=|"
                                   r"false_computation=|to_apply=|, )%([\w.\-]+)", ln)
                sub = [count(c) for c in names if c in comps and c not in fused]
                if sub:
                    fusions, others = fusions + max(s[0] for s in sub), others + max(
                        s[1] for s in sub)
            elif op is not None and op not in _TRIVIAL:
                others += 1
        return fusions, others

    f, o = count(entry) if entry else (0, 0)
    in_text = sum(1 for c, lines in comps.items() if c not in fused for ln in lines
                  if (m := _INSTR.match(ln)) and m.group(1) == "fusion")
    return {"fusions_in_text": in_text, "fusions_per_call": f, "other_ops_per_call": o,
            "while_loops": sorted(set(loops), reverse=True), "unknown_trip_counts": unknown[0]}


def step_cost(driver, config, lanes, world, counted_once: bool) -> dict:
    """Compile the per-second step (and its decision and frame alone), and return the step's
    compiled program, its raw XLA cost, its cost per second with the frame loop scaled up to
    its trip counts (when XLA counts loop bodies once), and its HLO kernels."""
    step = jax.jit(second_step(driver, config)).lower(lanes, world).compile()
    decide = jax.jit(decision_step(driver)).lower(lanes, world).compile()
    actions = decide(lanes, world)
    frame = jax.jit(frame_step(config)).lower(lanes, actions, world).compile()
    raw, c_dec, c_frame = xla_cost(step), xla_cost(decide), xla_cost(frame)
    n_dec = config.fps // rollout.frames_per_decision(driver, config)
    extra_frames, extra_dec = (config.fps - 1, n_dec - 1) if counted_once else (0, 0)
    scaled = {k: raw[k] + extra_frames * c_frame[k] + extra_dec * c_dec[k] for k in raw}
    return {"compiled": step, "raw": raw, "decision": c_dec, "frame": c_frame,
            "per_second": scaled, "decisions_per_second": n_dec,
            "hlo": hlo_kernels(step.as_text()),
            "loops_inside_decision": hlo_kernels(decide.as_text())["while_loops"],
            "loops_inside_frame": hlo_kernels(frame.as_text())["while_loops"]}


# ---------------------------------------------------------------- what this machine can do


def copy_bandwidth(nbytes: int, repeats: int, min_s: float = 0.05) -> float:
    """Bytes/s of a NumPy copy of `nbytes` (float32; read + written = 2 x nbytes per copy),
    median of `repeats` timings of enough back-to-back copies to last about `min_s`."""
    n = max(1024, nbytes // 4)
    src, dst = np.ones(n, np.float32), np.empty(n, np.float32)
    t0 = time.perf_counter()
    np.copyto(dst, src)
    inner = max(1, int(min_s / max(time.perf_counter() - t0, 1e-7)))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            np.copyto(dst, src)
        times.append((time.perf_counter() - t0) / inner)
    return 2 * 4 * n / float(np.median(times))


def cores_used(fn, *args, calls: int = 3) -> float:
    """This process's CPU seconds per wall second over `calls` calls of compiled `fn`: about
    how many cores it keeps busy (XLA may run a matmul on several threads)."""
    jax.block_until_ready(fn(*args))
    cpu0, t0 = time.process_time(), time.perf_counter()
    for _ in range(calls):
        jax.block_until_ready(fn(*args))
    return (time.process_time() - cpu0) / (time.perf_counter() - t0)


def tree_bytes(tree) -> int:
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree)))


# ---------------------------------------------------------------- the roofline


def roofline(cost: dict, work: dict, limits: dict, wall_s: float) -> dict:
    """Per-unit costs, the roofline limit and the fraction reached, for `work` ({unit: count
    per call}, e.g. pedestrian_steps, decisions), the scaled `cost` of one call (flops,
    bytes), `limits` (flops_per_s, and bandwidths in bytes/s by name) and the call's wall time
    `wall_s` (seconds)."""
    t_flops = cost["flops"] / limits["flops_per_s"]
    out = {"wall_s": wall_s, "time_at_peak_flops_s": t_flops}
    for unit, n in work.items():
        out[f"flops_per_{unit}"] = cost["flops"] / n
        out[f"bytes_per_{unit}"] = cost["bytes"] / n
        out[f"{unit}_per_s"] = n / wall_s
    for bw_name in ("dram", "cache"):
        t_min = max(t_flops, cost["bytes"] / limits[f"{bw_name}_bytes_per_s"])
        out[f"{bw_name}_bound"] = "flops" if t_flops >= t_min else "bytes"
        for unit, n in work.items():
            out[f"{unit}_limit_{bw_name}"] = n / t_min
        out[f"fraction_of_{bw_name}_roofline"] = t_min / wall_s
    return out


def measure_driver(name: str, driver, lanes, slots: int, world, config, args, limits: dict,
                   counted_once: bool) -> dict:
    """Compiled step, cost, timing and roofline of one driver on `lanes` ([runs] lanes of
    `slots` pedestrian slots)."""
    cost = step_cost(driver, config, lanes, world, counted_once)
    active = int(jnp.sum(lanes.carry.peds.active))  # over all runs
    work = {"pedestrian_step": config.fps * active,
            "slot_step": args.runs * config.fps * slots}
    if name == "learned":
        work["decision"] = args.runs * cost["decisions_per_second"]
    compiled = cost.pop("compiled")
    wall = median_time(compiled, lanes, world, repeats=args.repeats)
    return {"slots": slots, "active_pedestrians": active, "work_per_call": work, "cost": cost,
            "cores_used": cores_used(compiled, lanes, world),
            "roofline": roofline(cost["per_second"], work, limits, wall)}


# ---------------------------------------------------------------- the network's floor


def network_flops(controller, batch: int) -> float:
    """FLOPs of one engine decision's dense arithmetic, from XLA's cost on `batch` egos
    divided by `batch`. For the ``small`` network, its heads on the patch layer (a conv and
    two FC layers): the engine sums the patch layer itself from the few pedestrians in view
    (``train.networks.small_q_from_pages``, about 224 FLOP per pedestrian, not counted), so
    this is the arithmetic any implementation of the decision must do. For the other networks,
    ``network.apply`` on the grid ``f32[L, H, W]``, which the engine builds for them."""
    from train.networks import PATCH, SmallQNetwork, head_names, small_head

    network = controller.network
    layers, rows, cols = controller.grid_config.shape
    speed = jnp.zeros((batch,), jnp.float32)
    if isinstance(network, SmallQNetwork):
        p = controller.params["params"]
        patches = jnp.zeros((batch, rows // PATCH, (cols + 2) // PATCH, network.patch_filters))

        def decide(p, patches, speed):
            return [small_head(network, head).apply({"params": p[head]}, patches,
                                                    speed[:, None]) for head in head_names(network)]

        compiled = jax.jit(decide).lower(p, patches, speed).compile()
    else:
        obs = crowdsim.Observation(grid=jnp.zeros((batch, layers, rows, cols), jnp.float32),
                                   speed=speed)
        compiled = jax.jit(network.apply).lower(controller.params, obs).compile()
    return xla_cost(compiled)["flops"] / batch


def no_decision(view) -> jax.Array:
    """A driver that decides nothing (full brake at every frame): its engine second is the
    frames and the second's samples alone, a part of every driver's second."""
    return jnp.int32(0)


def network_products(controller, batch: int, decisions: int):
    """(fn, args, flops): a jitted program of nothing but the dense matrix products of
    `decisions` batched decisions of the ``small`` network's heads on `batch` egos, at the
    shapes of their layers, and the FLOPs it does (2 M K N per product). The conv kernel
    f32[k, k, C, F] is its im2col product f32[batch x positions, k k C] @ f32[k k C, F] (the
    positions: the first FC layer's inputs less the speed, over F), each FC kernel f32[K, N]
    f32[batch, K] @ f32[K, N]. Each decision has inputs of its own (a scan over stacked
    inputs), so nothing is hoisted out of the loop or shared between decisions. None for a
    network without the patch layer (the engine builds the grid for those)."""
    from train.networks import SmallQNetwork, head_names

    if not isinstance(controller.network, SmallQNetwork):
        return None
    p = controller.params["params"]
    shapes = []  # (M, K, N) of every product of one decision
    for head in head_names(controller.network):
        layers = p[head]
        conv = layers["Conv_0"]["kernel"]
        k, _, c, f = conv.shape
        fc = [layers[name]["kernel"] for name in sorted(n for n in layers if n.startswith("Dense"))]
        positions = (fc[0].shape[0] - 1) // f
        shapes.append((batch * positions, k * k * c, f))
        shapes += [(batch, w.shape[0], w.shape[1]) for w in fc]
    keys = jax.random.split(jax.random.key(0), 2 * len(shapes))
    xs = [jax.random.normal(keys[2 * i], (decisions, m, kk), jnp.float32)
          for i, (m, kk, _) in enumerate(shapes)]
    ws = [jax.random.normal(keys[2 * i + 1], (kk, n), jnp.float32)
          for i, (_, kk, n) in enumerate(shapes)]

    def products(xs, ws):
        def one(_, x):
            return None, [a @ w for a, w in zip(x, ws)]

        return jax.lax.scan(one, None, xs)[1]

    flops = decisions * sum(2 * m * kk * n for m, kk, n in shapes)
    return jax.jit(products), (xs, ws), float(flops)


def experiment_travel(town, mean_travel_s: float | None) -> dict:
    """{name: seconds per run} the experiment's floors are printed at: "speed_limit" (the
    paths' mean length at the town's speed limit: no run can be shorter) and, when given,
    "given" (`mean_travel_s`)."""
    speed_limit = rollout.SimConfig().vehicle.speed_limit
    free_flow_s = float(np.mean([p.length_m for p in town.paths])) / speed_limit
    return {"speed_limit": free_flow_s} | ({"given": mean_travel_s} if mean_travel_s else {})


def print_experiment_floor(f: dict, where: str, what: str) -> None:
    """One line per travel time of `f` ("mean_travel_s", "experiment_floor_s",
    "experiment_runs"): `f['experiment_runs']` runs of that length `where` take at least
    `what`."""
    for k, t in f["mean_travel_s"].items():
        which = ("every path at the speed limit" if k == "speed_limit"
                 else "the given mean travel time")
        print(f"  {f['experiment_runs']} runs of {t:.1f} s ({which}){where}: {what} "
              f"{f['experiment_floor_s'][k]:.1f} s")


def network_floor(controller, rule: dict, learned: dict, limits: dict, fps: int,
                  town, experiment_runs: int, mean_travel_s: float | None) -> dict:
    """Lower bounds on the learned driver's engine time on this machine. A run-second holds
    ``decisions`` decisions, each at least the Q-network's own FLOPs at the measured matmul
    rate (:func:`network_flops`), and `fps` frames, each at least its roofline time as
    compiled (its XLA FLOPs at the matmul rate or its bytes at the in-cache bandwidth,
    whichever is longer). Returns the bound on the learned engine's run-seconds/s, its ratio
    to the rule driver's engine measured in this run (one device each), and the least time the
    network's arithmetic alone takes for ``experiment_runs`` runs: at the town's speed limit (a
    hard bound: every path driven at 10 m/s without a stop) and, when given, at a mean travel
    time of `mean_travel_s` seconds per run."""
    decisions = learned["cost"]["decisions_per_second"]
    runs = learned["work_per_call"]["decision"] // decisions
    flops = network_flops(controller, int(runs))
    per_decision_s = flops / limits["flops_per_s"]
    frame = learned["cost"]["frame"]  # one frame of all `runs` lanes
    frame_s = max(frame["flops"] / limits["flops_per_s"],
                  frame["bytes"] / limits["cache_bytes_per_s"]) / runs
    best_run_second_s = decisions * per_decision_s + fps * frame_s
    rule_run_s_per_s = runs / rule["roofline"]["wall_s"]
    travel = experiment_travel(town, mean_travel_s)
    return {"network_flops_per_decision": flops,
            "decision_limit_at_matmul_rate": 1.0 / per_decision_s,
            "decisions_per_run_second_s": decisions * per_decision_s,
            "frames_per_run_second_s": fps * frame_s,
            "learned_run_seconds_per_s_limit": 1.0 / best_run_second_s,
            "rule_run_seconds_per_s": rule_run_s_per_s,
            "learned_over_rule_limit": 1.0 / (best_run_second_s * rule_run_s_per_s),
            "experiment_runs": experiment_runs,
            "experiment_floor_s": {k: experiment_runs * t * decisions * per_decision_s
                                   for k, t in travel.items()},
            "mean_travel_s": travel}


def print_floor(f: dict) -> None:
    print(f"\n[the network's floor] {f['network_flops_per_decision']:.0f} FLOP per decision "
          f"(XLA's cost of the Q-network's dense layers): at most "
          f"{f['decision_limit_at_matmul_rate']:.3e} decisions/s at the matmul rate")
    print(f"  a run-second at best: decisions {1e3 * f['decisions_per_run_second_s']:.4f} ms "
          f"+ frames at their roofline {1e3 * f['frames_per_run_second_s']:.4f} ms; the learned "
          f"engine at most {f['learned_run_seconds_per_s_limit']:.0f} run-seconds/s against the "
          f"rule driver's {f['rule_run_seconds_per_s']:.0f} measured: at most "
          f"{f['learned_over_rule_limit']:.3f}x")
    print_experiment_floor(f, "", "the network's arithmetic alone takes")


def interleaved_min(calls: dict, rounds: int) -> dict:
    """{name: the least seconds of one call} of compiled calls ``{name: (fn, args)}``, each
    called once per round, in turn, for `rounds` rounds after one warm-up call: on a shared
    machine whose speed drifts from minute to minute, the kernels compared see the same
    drift."""
    for fn, fn_args in calls.values():
        jax.block_until_ready(fn(*fn_args))
    best = {name: float("inf") for name in calls}
    for _ in range(rounds):
        for name, (fn, fn_args) in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*fn_args))
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def measured_floor(controller, drivers: dict, decisions: int, lanes, world, config, args,
                   town) -> dict:
    """Lower bounds on the learned driver's engine time from what this machine does now, on
    the same lanes and device: a learned run-second holds at least the engine second of a
    driver that decides nothing (:func:`no_decision`: the frames and the second's samples) and
    the network's own products for its `decisions` decisions (:func:`network_products`, at
    XLA's matmul speed for those shapes), whatever else its decision costs. The rule and
    learned drivers' seconds, the still driver's and the products are timed in turn
    (:func:`interleaved_min`, ``4 x args.repeats`` rounds). Returns those times (one second of
    all the lanes), the cores each kept busy, the bound on the learned engine's run-seconds/s
    against the rule driver's, and the least engine time of ``args.experiment_runs`` runs on
    this machine's cores (its CPU time shared perfectly among them) at the speed limit and
    at ``args.mean_travel_s``."""
    runs = int(lanes.path_i.shape[0])
    seconds = {name: jax.jit(second_step(d, config)).lower(lanes, world).compile()
               for name, d in (drivers | {"still": no_decision}).items()}
    calls = {name: (fn, (lanes, world)) for name, fn in seconds.items()}
    fn, fn_args, flops = network_products(controller, runs, decisions)
    calls["products"] = (fn, fn_args)
    t = interleaved_min(calls, 4 * args.repeats)
    cores = {name: cores_used(f, *f_args) for name, (f, f_args) in calls.items()}
    travel = experiment_travel(town, args.mean_travel_s)
    return floor_from_times(t, cores, flops, runs, decisions, os.cpu_count() or 1, travel,
                            args.experiment_runs)


def floor_from_times(t: dict, cores: dict, flops: float, runs: int, decisions: int,
                     n_cores: int, travel: dict, experiment_runs: int) -> dict:
    """:func:`measured_floor`'s bounds from its times `t` (seconds of one call: "rule",
    "learned", "still": one engine second of `runs` lanes; "products": the network's products
    of `decisions` decisions of all of them, `flops` FLOPs), the cores each call kept busy,
    this machine's `n_cores` and `travel` ({name: seconds per run})."""
    second_s = t["still"] + t["products"]
    cpu_s = t["still"] * cores["still"] + t["products"] * cores["products"]
    return {"runs": runs, "decisions_per_run_second": decisions, "seconds_s": t,
            "cores_used": cores, "products_flops": flops,
            "products_flops_per_s": flops / t["products"],
            "learned_run_seconds_per_s_limit": runs / second_s,
            "rule_run_seconds_per_s": runs / t["rule"],
            "learned_run_seconds_per_s": runs / t["learned"],
            "learned_over_rule": t["rule"] / t["learned"],
            "learned_over_rule_limit": t["rule"] / second_s,
            # the products' speed at which the bound would reach 0.7x (inf: not even free)
            "products_flops_per_s_for_0_7x": (flops / (t["rule"] / 0.7 - t["still"])
                                              if t["rule"] / 0.7 > t["still"] else float("inf")),
            "cores": n_cores, "experiment_runs": experiment_runs, "mean_travel_s": travel,
            "experiment_floor_s": {k: experiment_runs * tr * cpu_s / runs / n_cores
                                   for k, tr in travel.items()}}


def print_measured_floor(f: dict) -> None:
    t, c = f["seconds_s"], f["cores_used"]
    print(f"\n[the learned driver's floor as this machine runs] one second of {f['runs']} "
          f"runs, least of interleaved calls: rule driver {1e3 * t['rule']:.3f} ms, learned "
          f"{1e3 * t['learned']:.3f} ms; a driver that decides nothing {1e3 * t['still']:.3f} "
          f"ms ({c['still']:.1f} cores) + the network's products of "
          f"{f['decisions_per_run_second']} decisions {1e3 * t['products']:.3f} ms "
          f"({f['products_flops_per_s'] / 1e9:.1f} GFLOP/s, {c['products']:.1f} cores)")
    print(f"  the learned engine at most {f['learned_run_seconds_per_s_limit']:.0f} "
          f"run-seconds/s (now {f['learned_run_seconds_per_s']:.0f}) against the rule driver's "
          f"{f['rule_run_seconds_per_s']:.0f}: at most {f['learned_over_rule_limit']:.3f}x "
          f"(now {f['learned_over_rule']:.3f}x); 0.7x would need the products at "
          f"{f['products_flops_per_s_for_0_7x'] / 1e9:.1f} GFLOP/s and nothing else in a decision")
    print_experiment_floor(f, f" on {f['cores']} cores", "engine time at least")


# ---------------------------------------------------------------- report


def print_driver(name: str, r: dict, fps: int) -> None:
    c, h, f = r["cost"], r["cost"]["hlo"], r["roofline"]
    raw, per = c["raw"], c["per_second"]
    print(f"\n[{name}] {r['slots']} pedestrian slots per run, {r['active_pedestrians']} active "
          f"pedestrians in all runs, {c['decisions_per_second']} decisions per run-second")
    print(f"  XLA cost of the step as compiled (loop bodies once): {raw['flops'] / 1e6:.2f} "
          f"MFLOP, {raw['bytes'] / MIB:.2f} MiB accessed")
    print(f"  one frame alone {c['frame']['flops'] / 1e6:.3f} MFLOP {c['frame']['bytes'] / MIB:.3f}"
          f" MiB; one decision alone {c['decision']['flops'] / 1e6:.3f} MFLOP "
          f"{c['decision']['bytes'] / MIB:.3f} MiB (while loops inside: decision "
          f"{c['loops_inside_decision']}, frame {c['loops_inside_frame']})")
    print(f"  per simulated second (scaled to {fps} frames): {per['flops'] / 1e6:.2f} MFLOP, "
          f"{per['bytes'] / MIB:.2f} MiB accessed")
    print(f"  HLO: {h['fusions_in_text']} fusions in the text; executed per second "
          f"{h['fusions_per_call']} fusions + {h['other_ops_per_call']} unfused ops "
          f"(~{h['fusions_per_call'] / fps:.0f} fusion passes per frame); while loops "
          f"(trip count, fusions per iteration): {h['while_loops']}"
          + (f", {h['unknown_trip_counts']} of unknown trip count" if h["unknown_trip_counts"]
             else ""))
    for unit in r["work_per_call"]:
        print(f"  per {unit}: {f[f'flops_per_{unit}']:.1f} FLOP, "
              f"{f[f'bytes_per_{unit}']:.1f} B (arithmetic intensity "
              f"{f[f'flops_per_{unit}'] / max(f[f'bytes_per_{unit}'], 1e-30):.2f} FLOP/B)")
    if "decision" in r["work_per_call"]:
        runs = r["work_per_call"]["decision"] // c["decisions_per_second"]
        print(f"  the decision alone, per decision: {c['decision']['flops'] / runs:.1f} FLOP, "
              f"{c['decision']['bytes'] / runs:.1f} B (the line above also holds the frames)")
    print(f"  step {1e3 * f['wall_s']:.2f} ms on {r['cores_used']:.1f} cores (at the matmul "
          f"rate its FLOPs would take {1e3 * f['time_at_peak_flops_s']:.3f} ms)")
    for unit in ("pedestrian_step", "decision"):
        if unit not in r["work_per_call"]:
            continue
        print(f"  {unit.replace('_', '-')}s/s: ours {f[f'{unit}_per_s']:.3e}; limit "
              f"{f[f'{unit}_limit_dram']:.3e} (DRAM, {f['dram_bound']}-bound), "
              f"{f[f'{unit}_limit_cache']:.3e} (cache, {f['cache_bound']}-bound)")
    print(f"  fraction of the roofline reached: {f['fraction_of_dram_roofline']:.2%} (DRAM "
          f"bandwidth), {f['fraction_of_cache_roofline']:.2%} (in-cache bandwidth)"
          + (" (over 100%: the state fits in cache, DRAM bandwidth is no ceiling)"
             if f["fraction_of_dram_roofline"] > 1 else ""))


def run(args) -> dict:
    from crowdsim.driver import make_rule_based_driver
    from train.driver import make_dqn_driver

    info = machine()
    config = rollout.SimConfig()
    town = crowdsim.load_town()
    world = rollout.build_world(town, crowdsim.load_demand(), config)
    print(f"machine: {info['cpu']}, {info['cores']} cores, jax {info['jax']}, devices "
          f"{info['devices']}, load average {info['load_average']}")
    print(f"sizes: {args.traversal}, {args.runs} runs, {config.fps} FPS, repeats {args.repeats}, "
          f"bandwidth array {args.bandwidth_mib} MiB, matmul {args.matmul_n}")
    counted_once = while_counted_once()
    print(f"XLA cost analysis counts a while body once: {counted_once}"
          + (" (frame loop scaled up by its trip counts)" if counted_once else ""))
    lanes, slots = fresh_lanes(town, world, config, args.traversal, args.runs)
    state = tree_bytes(lanes)
    rate = matmul_rate(args.matmul_n, args.repeats)
    a = jnp.ones((args.matmul_n, args.matmul_n), jnp.float32)
    matmul_cores = cores_used(jax.jit(jnp.dot), a, a)
    limits = {"flops_per_s": rate,
              "dram_bytes_per_s": copy_bandwidth(args.bandwidth_mib * MIB, args.repeats),
              "cache_bytes_per_s": copy_bandwidth(max(state, MIB // 4), args.repeats)}
    print(f"matmul {args.matmul_n} x {args.matmul_n} float32: {rate / 1e9:.1f} GFLOP/s on "
          f"{matmul_cores:.1f} cores; copy bandwidth "
          f"{limits['dram_bytes_per_s'] / 1e9:.1f} GB/s ({args.bandwidth_mib} MiB array), "
          f"{limits['cache_bytes_per_s'] / 1e9:.1f} GB/s (the lanes' state, "
          f"{state / MIB:.2f} MiB)")
    drivers = {"rule": make_rule_based_driver(config.rule_driver, config.vehicle),
               "learned": make_dqn_driver(None, config)}
    out = {"machine": info, "traversal": args.traversal, "runs": args.runs, "fps": config.fps,
           "repeats": args.repeats, "while_body_counted_once": counted_once,
           "state_bytes": state, "limits": limits, "matmul_cores_used": matmul_cores}
    for name, driver in drivers.items():
        out[name] = measure_driver(name, driver, lanes, slots, world, config, args, limits,
                                   counted_once)
        print_driver(name, out[name], config.fps)
    out["floor"] = network_floor(drivers["learned"].controller, out["rule"], out["learned"],
                                 limits, config.fps, town, args.experiment_runs,
                                 args.mean_travel_s)
    print_floor(out["floor"])
    out["measured_floor"] = measured_floor(
        drivers["learned"].controller, drivers, out["learned"]["cost"]["decisions_per_second"],
        lanes, world, config, args, town)
    print_measured_floor(out["measured_floor"])
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=64, help="lanes in the batch (runs)")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per measurement")
    ap.add_argument("--traversal", default="A Fri 17:00", help='e.g. "A Fri 17:00"')
    ap.add_argument("--bandwidth-mib", type=int, default=256,
                    help="array size of the DRAM bandwidth copy (MiB)")
    ap.add_argument("--matmul-n", type=int, default=1024)
    ap.add_argument("--experiment-runs", type=int, default=14_700,
                    help="runs of the experiment whose floor is printed (147 x 100)")
    ap.add_argument("--mean-travel-s", type=float, default=None,
                    help="also the floor at this mean travel time per run (seconds)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results_roofline.json"))
    args = ap.parse_args(argv)
    if args.mean_travel_s is not None and not args.mean_travel_s > 0:
        ap.error(f"--mean-travel-s: must be positive (got {args.mean_travel_s!r})")
    for name in ("runs", "repeats", "bandwidth_mib", "matmul_n", "experiment_runs"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')}: must be a positive integer")
    check_or_exit(output_file, "--out", args.out)  # before any measurement
    doc = run(args)
    write_text(args.out, json.dumps(doc, indent=2, default=float))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
