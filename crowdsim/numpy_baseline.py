"""The same traversal model written plainly in NumPy: one run at a time, vectorised over
pedestrians, a Python loop over frames (the way common Python crowd simulators are written).

It is the baseline of ``benchmarks/bench_sim.py`` and an independent re-statement of the JAX
engine's model: started from the same initial state, both produce the same trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdsim.rollout import SimConfig

F32 = np.float32
_GOLDEN = np.uint32(0x9E3779B9)


def hash_u32(x: np.ndarray) -> np.ndarray:
    """NumPy twin of crowdsim.pedestrians.hash_u32."""
    x = x.astype(np.uint32)
    with np.errstate(over="ignore"):
        x = x ^ (x >> np.uint32(16))
        x = x * np.uint32(0x7FEB352D)
        x = x ^ (x >> np.uint32(15))
        x = x * np.uint32(0x846CA68B)
        return x ^ (x >> np.uint32(16))


def destination_index(seed, leg, n):
    """NumPy twin of crowdsim.pedestrians.destination_index."""
    with np.errstate(over="ignore"):
        h = hash_u32(seed ^ (leg.astype(np.uint32) * _GOLDEN))
    return (h % np.maximum(n, 1).astype(np.uint32)).astype(np.int64)


def to_local(points, origin, yaw):
    d = points - origin
    c, s = np.cos(yaw, dtype=F32), np.sin(yaw, dtype=F32)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


@dataclass
class NumpyRun:
    """Mutable state of one run (float32 like the JAX engine)."""

    car_pos: np.ndarray  # f32[2]
    car_yaw: np.float32
    car_speed: np.float32
    car_seg: int
    car_progress: np.float32
    arrived: bool
    ped_pos: np.ndarray  # f32[P, 2]
    ped_dest: np.ndarray  # f32[P, 2]
    ped_speed: np.ndarray  # f32[P]
    ped_active: np.ndarray  # bool[P]
    ped_group: np.ndarray  # i64[P]
    ped_leg: np.ndarray  # u32[P]
    ped_seed: np.ndarray  # u32[P]
    ped_waiting: np.ndarray  # bool[P]


def run_traversal(
    run: NumpyRun, route: dict, points: np.ndarray, n_points: np.ndarray, config: SimConfig,
    n_seconds: int,
) -> dict:
    """Simulate one run to arrival or `n_seconds`; returns the same per-run outputs as JAX.

    route: dict of NumPy arrays xy f32[W, 2], n, spacing_m, length_m, advisory_speed f32[W].
    """
    vp = config.vehicle
    dt = F32(1.0 / config.fps)
    near = np.zeros(n_seconds, np.int32)
    valid = np.zeros(n_seconds, bool)
    touching = np.zeros(len(run.ped_pos), bool)
    collisions, frames = 0, 0
    min_gap, max_speed = F32(np.inf), F32(0.0)
    r2 = F32(config.near_radius_m) ** 2
    sec = 0
    while sec < n_seconds and not run.arrived:
        d = run.ped_pos - run.car_pos
        near[sec] = int(np.sum(run.ped_active & (np.sum(d * d, axis=-1) <= r2)))
        valid[sec] = True
        for _ in range(config.fps):
            was_arrived = run.arrived
            action = _rule_action(run, route, config)
            _vehicle_step(run, F32((-1.0, -0.4, 0.2, 1.0)[action]), route, vp, dt)
            _pedestrian_step(run, points, n_points, dt, config)
            loc = to_local(run.ped_pos, run.car_pos, run.car_yaw)
            dx = np.maximum(np.abs(loc[:, 0]) - F32(0.5 * vp.length_m), F32(0))
            dy = np.maximum(np.abs(loc[:, 1]) - F32(0.5 * vp.width_m), F32(0))
            gap = np.sqrt(dx * dx + dy * dy) - F32(0.3)
            now_touch = run.ped_active & (gap <= 0) & (not was_arrived)
            collisions += int(np.sum(now_touch & ~touching))
            touching = now_touch
            if not was_arrived:
                frames += 1
                if run.ped_active.any():
                    min_gap = min(min_gap, F32(gap[run.ped_active].min()))
                max_speed = max(max_speed, run.car_speed)
        sec += 1
    return {
        "near_counts": near, "valid": valid, "collisions": collisions,
        "duration_s": F32(frames) / F32(config.fps), "stalled": not run.arrived,
        "min_gap_m": min_gap, "max_speed": max_speed,
        "n_pedestrians": int(run.ped_active.sum()),
    }


def _velocity(run: NumpyRun) -> np.ndarray:
    delta = run.ped_dest - run.ped_pos
    dist = np.sqrt(np.sum(delta * delta, axis=-1, keepdims=True))
    v = delta / np.maximum(dist, F32(1e-6)) * run.ped_speed[:, None]
    ok = (run.ped_active & ~run.ped_waiting)[:, None] & (dist > 1e-6)
    return np.where(ok, v, F32(0)).astype(F32)


def _rule_action(run: NumpyRun, route: dict, config: SimConfig) -> int:
    vp, rd = config.vehicle, config.rule_driver
    now = to_local(run.ped_pos, run.car_pos, run.car_yaw)
    later = to_local(run.ped_pos + F32(rd.predict_s) * _velocity(run), run.car_pos, run.car_yaw)
    half_w = F32(0.5 * vp.width_m + rd.corridor_margin_m)
    front = F32(0.5 * vp.length_m + 0.3)
    in_way = run.ped_active & (now[:, 0] > 0) & (now[:, 0] < F32(rd.lookahead_m))
    in_way &= (np.abs(now[:, 1]) < half_w) | (np.abs(later[:, 1]) < half_w)
    gap = np.min(np.where(in_way, now[:, 0] - front, F32(np.inf))) if len(now) else F32(np.inf)
    v = run.car_speed
    ttc = gap / max(v, F32(0.1))
    stopping = F32(rd.standstill_gap_m) + v * v / F32(2.0 * rd.comfort_decel)
    if gap < stopping or ttc < rd.ttc_brake_s:
        return 0
    if ttc < rd.ttc_slow_s:
        return 1
    target = min(F32(rd.cruise_speed), route["advisory_speed"][run.car_seg])
    return 3 if v < target - F32(1.0) else (2 if v < target else 1)


def _vehicle_step(run: NumpyRun, throttle, route: dict, vp, dt) -> None:
    if run.arrived:
        run.car_speed = F32(0.0)
        return
    accel = throttle * F32(vp.accel_max) if throttle >= 0 else throttle * F32(vp.brake_max)
    speed = F32(np.clip(run.car_speed + accel * dt, 0.0, vp.max_speed))
    look = F32(np.clip(2.0 + 0.6 * speed, 3.0, 12.0))
    n = int(route["n"])
    ti = min(run.car_seg + 1 + int(np.ceil(look / F32(1.0))), n - 1)
    tgt = to_local(route["xy"][ti], run.car_pos, run.car_yaw)
    dist = max(F32(np.sqrt(np.sum(tgt * tgt))), F32(1e-3))
    alpha = np.arctan2(tgt[1], tgt[0])
    steer = np.clip(np.arctan2(F32(2.0 * vp.wheelbase_m) * np.sin(alpha), dist),
                    -vp.max_steer_rad, vp.max_steer_rad)
    yaw = F32(run.car_yaw + speed / F32(vp.wheelbase_m) * np.tan(steer) * dt)
    pos = (run.car_pos + speed * dt * np.array([np.cos(yaw), np.sin(yaw)], F32)).astype(F32)
    idx = np.minimum(run.car_seg + np.arange(6), n - 2)
    a = route["xy"][idx]
    ab = route["xy"][idx + 1] - a
    t = np.clip(np.sum((pos - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), F32(1e-9)), 0, 1)
    gap = pos - (a + t[:, None] * ab)
    best = int(np.argmin(np.sum(gap * gap, -1)))
    seg = max(int(idx[best]), run.car_seg)
    progress = max(run.car_progress, F32((F32(seg) + F32(t[best])) * route["spacing_m"]))
    run.car_pos, run.car_yaw, run.car_speed = pos, yaw, speed
    run.car_seg, run.car_progress = seg, progress
    run.arrived = bool(progress >= route["length_m"] - F32(0.5))


def _pedestrian_step(run: NumpyRun, points, n_points, dt, config: SimConfig) -> None:
    vp, rd = config.vehicle, config.rule_driver
    old_pos, old_dest, old_leg = run.ped_pos, run.ped_dest, run.ped_leg
    delta = old_dest - old_pos
    dist = np.sqrt(np.sum(delta * delta, axis=-1))
    reach = run.ped_speed * dt
    arrived = dist <= reach
    frac = np.where(arrived, F32(1.0), reach / np.maximum(dist, F32(1e-6)))
    moved = old_pos + delta * frac[:, None]
    leg = old_leg + arrived.astype(np.uint32)
    nxt = points[run.ped_group, destination_index(run.ped_seed, leg, n_points[run.ped_group])]
    act = run.ped_active
    pos = np.where(act[:, None], moved, old_pos)
    dest = np.where((arrived & act)[:, None], nxt, old_dest)
    leg = np.where(act, leg, old_leg)
    waiting = np.zeros_like(act)
    if config.pedestrians_yield:
        behind = F32(0.5 * vp.length_m + config.yield_margin_m)
        ahead = F32(0.5 * vp.length_m + config.yield_gap_m) + run.car_speed * F32(
            config.yield_time_s
        )
        half_w = F32(0.5 * vp.width_m + rd.corridor_margin_m + config.yield_margin_m)
        lo_old = to_local(old_pos, run.car_pos, run.car_yaw)
        lo_new = to_local(pos, run.car_pos, run.car_yaw)

        def inside(lo):
            return (lo[:, 0] >= -behind) & (lo[:, 0] <= ahead) & (np.abs(lo[:, 1]) <= half_w)

        inside_old = inside(lo_old) & act
        wait = inside(lo_new) & ~inside_old & act
        y_dest = to_local(old_dest, run.car_pos, run.car_yaw)[:, 1]
        beside = np.abs(lo_old[:, 0]) <= F32(0.5 * vp.length_m)
        side = np.where(beside, np.sign(lo_old[:, 1]), np.sign(y_dest)).astype(F32)
        side = np.where(side == 0, F32(1.0), side)
        left = np.array([-np.sin(run.car_yaw), np.cos(run.car_yaw)], F32)
        escape = old_pos + (side * run.ped_speed * dt)[:, None] * left
        hold = wait | inside_old
        pos = np.where(inside_old[:, None], escape, np.where(wait[:, None], old_pos, pos))
        dest = np.where(hold[:, None], old_dest, dest)
        leg = np.where(hold, old_leg, leg)
        waiting = wait
    run.ped_pos, run.ped_dest, run.ped_leg = pos.astype(F32), dest.astype(F32), leg
    run.ped_waiting = waiting
