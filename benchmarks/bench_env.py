"""Env steps per second, with observations, against one NumPy env in a Python loop. Not a test.

(a) crowdsim.IntersectionEnv ("intersection-3way"): ``env.step`` (auto-reset, grid observation
    and final observation) vmapped over B envs and scanned over T steps inside one jit, random
    actions, B = 1, 64, 1024, 4096; on one XLA CPU device (one thread runs the batch) and with
    the batch split over one device per core. Best of 3 timed calls after a warm-up call.
(b) The same env written plainly in NumPy below (vectorised over pedestrians, one env, stepped
    in a Python loop and reset on done: the usual gym way). Before timing, it is stepped from
    the JAX env's initial state alongside the JAX env to show it is the same model.

Run: .venv/bin/python benchmarks/bench_env.py [--work 50000] [--numpy-steps 3000] [--out FILE]
Target (2-core CPU): >= 1e5 env steps/s with observations at the best batch size.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# Expose the CPU cores as separate XLA devices (set before JAX starts), so that a batch can be
# split over them; a run on one device is unaffected.
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_"
                               f"device_count={os.cpu_count() or 1}").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

import crowdsim  # noqa: E402
from crowdsim.atomic import write_text  # noqa: E402
from crowdsim.numpy_baseline import (  # noqa: E402
    NumpyRun,
    destination_index,
    pedestrian_step,
    run_from,
    to_local,
    vehicle_step,
)
from crowdsim.paths import check_or_exit, output_file

F32 = np.float32
THROTTLE = np.array(crowdsim.ACTION_THROTTLE, F32)


# --------------------------------------------------------------------------------------------
# (b) The env in plain NumPy.
# --------------------------------------------------------------------------------------------
class NumpyEnv:
    """One env, float32 NumPy, same model as crowdsim.env (no auto-reset): the car and the
    walkers of crowdsim.numpy_baseline, the reward and grid written out below."""

    def __init__(self, params, seed: int = 0):
        scene = params.scene
        self.route = {k: np.asarray(v) for k, v in {
            "xy": scene.route.xy, "n": scene.route.n, "spacing_m": scene.route.spacing_m,
            "length_m": scene.route.length_m, "advisory_speed": scene.route.advisory_speed,
        }.items()}
        self.p = {k: np.asarray(v) for k, v in {
            "points": scene.points, "n_points": scene.n_points, "roads": scene.roads,
            "n_spawn": scene.n_spawn_points, "arrival": scene.slot_arrival_step,
            "max_steps": params.max_steps_in_episode,
        }.items()}
        self.sim, self.rp, self.cfg = params.sim, params.reward, params.obs
        self.vp = params.sim.vehicle
        self.dt = F32(1.0 / params.sim.fps)
        self.lo_hi = (int(scene.n_initial_min), int(scene.n_initial_max))
        self.footprint = crowdsim.observation.footprint_mask(
            self.cfg, self.vp.length_m, self.vp.width_m)
        self.rng = np.random.default_rng(seed)

    def reset(self):
        """A fresh episode drawn with NumPy's generator; returns (grid, speed)."""
        p, rng = self.p, self.rng
        n = len(p["arrival"])
        initial = p["arrival"] == 0
        n0 = rng.integers(self.lo_hi[0], self.lo_hi[1] + 1)
        present = ~initial | (np.cumsum(initial) - 1 < n0)
        group = rng.integers(0, len(p["n_points"]), n)
        start = rng.integers(0, p["n_spawn"][group])
        seed = rng.integers(0, 2**32, n, dtype=np.uint32)
        leg = np.zeros(n, np.uint32)
        xy = self.route["xy"]
        d = xy[1] - xy[0]
        self.run = NumpyRun(
            car_pos=xy[0].astype(F32), car_yaw=F32(np.arctan2(d[1], d[0])), car_speed=F32(0),
            car_seg=0, car_progress=F32(0), arrived=False,
            ped_pos=p["points"][group, start].astype(F32),
            ped_dest=p["points"][group, destination_index(seed, leg, p["n_points"][group])]
            .astype(F32),
            ped_speed=rng.uniform(0.2, 1.8, n).astype(F32), ped_active=present & initial,
            ped_group=group, ped_leg=leg, ped_seed=seed, ped_waiting=np.zeros(n, bool),
            ped_wait_s=np.zeros(n, F32), ped_present=present,
            ped_appear_frame=p["arrival"].astype(np.int32),
        )
        self.time = 0
        return self.observe()

    def step(self, action: int):
        """(grid, speed), reward, terminated, truncated, info (outcome of the episode)."""
        run, p, vp, rp = self.run, self.p, self.vp, self.rp
        prev_speed, prev_progress = run.car_speed, run.car_progress
        vehicle_step(run, THROTTLE[action], self.route, vp, self.dt)
        self.time += 1
        gap = pedestrian_step(run, p["points"], p["n_points"], p["n_spawn"], p["roads"],
                              self.dt, self.sim, self.time)
        collision = bool(gap.min(initial=np.inf) <= 0)
        act = run.ped_active
        lo = to_local(run.ped_pos, run.car_pos, run.car_yaw)
        bx = lo[:, 0] - F32(0.5 * vp.length_m)
        d_l = min(np.min(np.where(act, np.hypot(bx, lo[:, 1] - F32(0.5 * vp.width_m)), np.inf),
                         initial=np.inf), rp.d2)
        d_r = min(np.min(np.where(act, np.hypot(bx, lo[:, 1] + F32(0.5 * vp.width_m)), np.inf),
                         initial=np.inf), rp.d2)
        v, d = run.car_speed, min(d_l, d_r)
        if collision:
            r = rp.r5
        elif v > rp.v2:
            r = rp.r3
        elif d > rp.d1:
            r = rp.r1 * (run.car_progress - prev_progress) + rp.r2 * v / rp.v2
        elif d <= rp.d3 and v > 0:
            r = rp.r6
        elif v < prev_speed and prev_speed > rp.v1:
            r = rp.r4
        elif v > rp.v1 and d <= rp.d4:
            r = rp.r7
        else:
            r = 0.0
        terminated = collision or run.arrived
        truncated = (self.time >= int(p["max_steps"])) and not terminated
        info = {"collision": collision, "goal": run.arrived}
        return self.observe(), F32(r), terminated, truncated, info

    def observe(self):
        """(grid f32[3, 40, 30], speed): the same grid as crowdsim.observation."""
        run, cfg = self.run, self.cfg
        grid = np.zeros((3, cfg.n_rows, cfg.n_cols), F32)
        grid[0] = self.footprint
        lo = to_local(run.ped_pos, run.car_pos, run.car_yaw)
        row = np.floor((F32(cfg.ahead_m) - lo[:, 0]) / F32(cfg.cell_m)).astype(np.int64)
        col = np.floor((F32(0.5 * cfg.width_m) - lo[:, 1]) / F32(cfg.cell_m)).astype(np.int64)
        ok = run.ped_active & (row >= 0) & (row < cfg.n_rows) & (col >= 0) & (col < cfg.n_cols)
        idx = np.flatnonzero(ok)[::-1]  # reversed: the lowest slot is written last, and wins
        delta = run.ped_dest - run.ped_pos
        dist = np.sqrt(np.sum(delta * delta, -1, keepdims=True))
        moving = (~run.ped_waiting & (dist[:, 0] > 1e-6))[:, None]
        vel = np.where(moving, delta / np.maximum(dist, F32(1e-6)) * run.ped_speed[:, None], 0)
        ego = run.car_speed * np.array([np.cos(run.car_yaw), np.sin(run.car_yaw)], F32)
        rel = np.sqrt(np.sum((vel - ego) ** 2, -1))
        dl = to_local(delta, np.zeros(2, F32), run.car_yaw)  # walking direction, ego frame
        head = np.rad2deg(np.arctan2(dl[:, 1], dl[:, 0]))
        r, c = row[idx], col[idx]
        grid[0, r, c] = 1.0
        grid[1, r, c] = rel[idx]
        grid[2, r, c] = head[idx]
        return grid, run.car_speed


def check_same_model(env, params, n_steps: int = 300) -> dict:
    """Step JAX and NumPy from one initial state with the same actions; report the agreement."""
    _, st = env.reset(jax.random.key(123), params)
    # start 30 m along the path, close to the crowd, so the grids hold pedestrians
    st = st.replace(car=st.car.replace(pos=params.route.xy[30], seg=jnp.int32(30)))
    ref = NumpyEnv(params)
    ref.run, ref.time = run_from(st.car, st.peds), int(st.time)
    step = jax.jit(env.step_env)
    rng = np.random.default_rng(0)
    worst = {"car_pos_m": 0.0, "ped_pos_m": 0.0, "reward": 0.0, "grid": 0.0,  # max |diff|
             "grids_with_pedestrians": 0, "steps": 0}
    agree_done = True
    for _ in range(n_steps):
        a = int(rng.integers(0, 4))
        obs, st, r, te, info = step(jax.random.key(0), st, jnp.int32(a), params)
        tr = info["truncated"]
        (grid, _), r_np, te_np, tr_np, _ = ref.step(a)
        worst["car_pos_m"] = max(worst["car_pos_m"],
                                 float(np.abs(np.asarray(st.car.pos) - ref.run.car_pos).max()))
        worst["ped_pos_m"] = max(worst["ped_pos_m"],
                                 float(np.abs(np.asarray(st.peds.pos) - ref.run.ped_pos).max()))
        worst["reward"] = max(worst["reward"], abs(float(r) - float(r_np)))
        worst["grid"] = max(worst["grid"], float(np.abs(np.asarray(obs.grid) - grid).max()))
        worst["grids_with_pedestrians"] += int(np.asarray(obs.grid)[1].any())
        agree_done &= (bool(te), bool(tr)) == (te_np, tr_np)
        worst["steps"] += 1
        if te_np or tr_np:
            break
    worst["done_flags_agree"] = agree_done
    return worst


# --------------------------------------------------------------------------------------------
# (a) The JAX env.
# --------------------------------------------------------------------------------------------
def jax_rate(env, params, batch: int, n_steps: int, devices: int = 1, repeats: int = 3) -> dict:
    """Env steps/s of `batch` envs over `n_steps` steps, the batch split over `devices` CPU
    devices (XLA runs each device's share on its own thread)."""
    mesh = Mesh(np.array(jax.devices()[:devices]), ("env",))
    per_env = NamedSharding(mesh, PartitionSpec("env"))
    per_step_env = NamedSharding(mesh, PartitionSpec(None, "env"))

    def run(reset_keys, step_keys):
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(reset_keys, params)

        def body(carry, keys):
            obs, state, total = carry
            k_act, k_step = jax.vmap(jax.random.split, out_axes=1)(keys)
            action = jax.vmap(lambda k: jax.random.randint(k, (), 0, 4))(k_act)
            obs, state, reward, _, _, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                k_step, state, action, params)
            return (obs, state, total + reward.sum()), None

        carry = (obs, state, jnp.float32(0))
        # The final observations and states are returned, so every step's must be computed.
        return jax.lax.scan(body, carry, step_keys)[0]

    fn = jax.jit(run)

    def keys(seed):
        k0, k1 = jax.random.split(jax.random.key(seed))
        return (jax.device_put(jax.random.split(k0, batch), per_env),
                jax.device_put(jax.random.split(k1, (n_steps, batch)), per_step_env))

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*keys(0)))
    first = time.perf_counter() - t0
    best = np.inf
    for i in range(repeats):
        args = jax.block_until_ready(keys(i + 1))
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return {"batch": batch, "devices": devices, "steps": n_steps, "seconds": best,
            "compile_s": first - best, "env_steps_per_s": batch * n_steps / best}


def numpy_rate(params, n_steps: int) -> dict:
    env = NumpyEnv(params, seed=0)
    rng = np.random.default_rng(1)
    env.reset()
    t0 = time.perf_counter()
    for _ in range(n_steps):
        _, _, te, tr, _ = env.step(int(rng.integers(0, 4)))
        if te or tr:
            env.reset()
    dt = time.perf_counter() - t0
    return {"steps": n_steps, "seconds": dt, "env_steps_per_s": n_steps / dt}


def run(work: int = 50_000, batches=(1, 64, 1024, 4096), numpy_steps: int = 3000,
        scenario: str = "intersection-3way") -> dict:
    """Both measurements, printed as they go; their figures as a dict."""
    env, params = crowdsim.make(scenario)

    print(f"{scenario}: {params.n_slots} pedestrian slots, grid {params.obs.shape}, "
          f"{jax.default_backend()} ({os.cpu_count()} CPUs)")
    same = check_same_model(env, params)
    print("NumPy port vs JAX env from one state, random actions (worst |difference|): "
          + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                      for k, v in same.items()))
    rows = []
    n_dev = len(jax.devices()) if jax.default_backend() == "cpu" else 1
    for b in batches:
        for d in sorted({1, n_dev}):
            if b % d:
                continue
            r = jax_rate(env, params, b, max(50, work // b), devices=d)
            rows.append(r)
            print(f"  JAX   B={b:5d} on {d} device(s) {r['env_steps_per_s']:12.4g} env steps/s  "
                  f"({r['steps']} steps in {r['seconds']:.3f} s, "
                  f"compile {r['compile_s']:.1f} s)")
    npr = numpy_rate(params, numpy_steps)
    print(f"  NumPy 1 env, Python loop  {npr['env_steps_per_s']:10.4g} env steps/s  "
          f"({npr['steps']} steps in {npr['seconds']:.3f} s)")
    best = max(rows, key=lambda r: r["env_steps_per_s"])
    ratio = best["env_steps_per_s"] / npr["env_steps_per_s"]
    print(f"best JAX (B={best['batch']}, {best['devices']} device(s)) / NumPy = {ratio:.1f}x; "
          f"target >= 1e5 env steps/s: "
          f"{'met' if best['env_steps_per_s'] >= 1e5 else 'NOT met'} "
          f"({best['env_steps_per_s']:.3g})")
    return {"scenario": scenario, "jax": rows, "numpy": npr, "ratio": ratio, "best": best,
            "same_model": same, "machine": {"python": platform.python_version(),
                                            "jax": jax.__version__,
                                            "backend": jax.default_backend(),
                                            "cpus": os.cpu_count()}}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=int, default=50_000, help="env steps per timed JAX call "
                    "(at least 50 steps of the batch)")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024, 4096])
    ap.add_argument("--numpy-steps", type=int, default=3000)
    ap.add_argument("--scenario", default="intersection-3way")
    ap.add_argument("--out", default=None, help="also write the figures as JSON here")
    args = ap.parse_args(argv)
    if args.out is not None:
        check_or_exit(output_file, "--out", args.out)  # before any measurement
    doc = run(args.work, args.batches, args.numpy_steps, args.scenario)
    if args.out:
        write_text(args.out, json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
