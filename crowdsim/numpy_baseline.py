"""The same traversal model written plainly in NumPy: one run at a time, vectorised over
pedestrians, a Python loop over frames (the way common Python crowd simulators are written).

It is the baseline of ``benchmarks/bench_sim.py`` and an independent re-statement of the JAX
engine's model (the car of :mod:`crowdsim.vehicle`, the walker model of
:mod:`crowdsim.pedestrians`: stop and check at the kerb, the car body an obstacle): started from
the same initial state, both produce the same trajectory. ``benchmarks/bench_env.py`` builds its
NumPy env on the same two steps.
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
    ped_wait_s: np.ndarray  # f32[P]
    ped_present: np.ndarray  # bool[P]
    ped_appear_frame: np.ndarray  # i32[P]


def run_from(car, peds) -> NumpyRun:
    """The NumPy state of a run drawn by the JAX engine (``crowdsim.rollout.init_run``)."""
    return NumpyRun(
        car_pos=np.asarray(car.pos), car_yaw=np.float32(car.yaw),
        car_speed=np.float32(car.speed), car_seg=int(car.seg),
        car_progress=np.float32(car.progress_m), arrived=bool(car.arrived),
        ped_pos=np.asarray(peds.pos), ped_dest=np.asarray(peds.dest),
        ped_speed=np.asarray(peds.speed), ped_active=np.asarray(peds.active),
        ped_group=np.asarray(peds.group).astype(np.int64), ped_leg=np.asarray(peds.leg),
        ped_seed=np.asarray(peds.seed), ped_waiting=np.asarray(peds.waiting),
        ped_wait_s=np.asarray(peds.wait_s), ped_present=np.asarray(peds.present),
        ped_appear_frame=np.asarray(peds.appear_frame),
    )


def run_traversal(
    run: NumpyRun, route: dict, points: np.ndarray, n_points: np.ndarray, roads: np.ndarray,
    config: SimConfig, n_seconds: int,
) -> dict:
    """Simulate one run to arrival or `n_seconds`; returns the same per-run outputs as JAX.

    route: dict of NumPy arrays xy f32[W, 2], n, spacing_m, length_m, advisory_speed f32[W];
    points f32[G, K, 2], n_points i32[G]: the town's landmarks (no exits); roads f32[G, R, 6]:
    the carriageways of each landmark (crowdsim.world.roads_by_group).
    """
    vp = config.vehicle
    dt = F32(1.0 / config.fps)
    near = np.zeros(n_seconds, np.int32)
    valid = np.zeros(n_seconds, bool)
    touching = np.zeros(len(run.ped_pos), bool)
    collisions, frames = 0, 0
    min_gap, max_speed = F32(np.inf), F32(0.0)
    r2 = F32(config.near_radius_m) ** 2
    near_miss = 0
    sec = 0
    while sec < n_seconds and not run.arrived:
        d = run.ped_pos - run.car_pos
        near[sec] = int(np.sum(run.ped_active & (np.sum(d * d, axis=-1) <= r2)))
        valid[sec] = True
        near_miss += int(near_miss_second(run, config))
        for _ in range(config.fps):
            was_arrived = run.arrived
            action = _rule_action(run, route, config)
            vehicle_step(run, F32((-1.0, -0.4, 0.2, 1.0)[action]), route, vp, dt)
            gap = pedestrian_step(run, points, n_points, n_points, roads, dt, config, frames + 1)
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
        "n_pedestrians": int(run.ped_active.sum()), "near_miss_s": near_miss,
    }


def time_to_collision(car_pos, car_yaw, car_vel, length_m, width_m, ped_pos, ped_vel,
                      radius_m) -> np.ndarray:
    """NumPy twin of crowdsim.ttc.time_to_collision: f32[P] seconds until each walker's disc
    (f32[P, 2] position m, velocity m/s) first touches the car's box, 0 touching, inf never."""
    p = to_local(ped_pos, car_pos, car_yaw)
    v = to_local(ped_vel - car_vel, np.zeros(2, F32), car_yaw)
    hl, hw, r = F32(0.5 * length_m), F32(0.5 * width_m), F32(radius_m)
    best = np.full(len(p), np.inf, F32)
    with np.errstate(divide="ignore", invalid="ignore"):
        for half in (np.array([hl + r, hw], F32), np.array([hl, hw + r], F32)):  # two slabs
            t1, t2 = (-half - p) / v, (half - p) / v
            inside = np.abs(p) <= half
            lo = np.where(v == 0, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
            hi = np.where(v == 0, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
            enter, leave = lo.max(axis=1), hi.min(axis=1)
            hit = (enter <= leave) & (leave >= 0)
            best = np.minimum(best, np.where(hit, np.maximum(enter, F32(0)), np.inf))
        for corner in ((hl, hw), (hl, -hw), (-hl, hw), (-hl, -hw)):  # four rounded corners
            d = p - np.array(corner, F32)
            b = np.sum(d * v, axis=1)
            c = np.sum(d * d, axis=1) - r * r
            disc = b * b - np.sum(v * v, axis=1) * c
            hit = (b < 0) & (disc >= 0)
            t = c / (-b + np.sqrt(np.maximum(disc, F32(0))))
            best = np.minimum(best, np.where(hit, np.maximum(t, F32(0)), np.inf))
    dx = np.maximum(np.abs(p[:, 0]) - hl, F32(0))
    dy = np.maximum(np.abs(p[:, 1]) - hw, F32(0))
    return np.where(np.sqrt(dx * dx + dy * dy) <= r, F32(0), best).astype(F32)


def near_miss_second(run: NumpyRun, config: SimConfig) -> bool:
    """Whether some walker in the scene, not touching the car, would be touched by the car's
    front within config.near_miss_ttc_s (the car at its speed along its yaw, walkers at
    _velocity)."""
    vp = config.vehicle
    heading = np.array([np.cos(run.car_yaw), np.sin(run.car_yaw)], F32)
    car_vel = run.car_speed * heading
    ped_vel = _velocity(run)
    ttc = time_to_collision(run.car_pos, run.car_yaw, car_vel, vp.length_m, vp.width_m,
                            run.ped_pos, ped_vel, 0.3)
    # the touch lies beyond the car's front and the car moves forward: the car drives into it
    p = to_local(run.ped_pos, run.car_pos, run.car_yaw)
    v = to_local(ped_vel - car_vel, np.zeros(2, F32), run.car_yaw)
    finite = np.isfinite(ttc)
    touch_x = p[:, 0] + np.where(finite, ttc, F32(0)) * v[:, 0]
    driven_into = finite & (np.dot(car_vel, heading) > 0) & (touch_x > F32(0.5 * vp.length_m))
    return bool(np.any(run.ped_active & driven_into & (ttc > 0)
                       & (ttc < F32(config.near_miss_ttc_s))))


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


def vehicle_step(run: NumpyRun, throttle, route: dict, vp, dt) -> None:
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


def _body_gap(pos, run: NumpyRun, vp) -> np.ndarray:
    loc = to_local(pos, run.car_pos, run.car_yaw)
    dx = np.maximum(np.abs(loc[:, 0]) - F32(0.5 * vp.length_m), F32(0))
    dy = np.maximum(np.abs(loc[:, 1]) - F32(0.5 * vp.width_m), F32(0))
    return np.sqrt(dx * dx + dy * dy) - F32(0.3)


def _on_road(pos, roads, radius: float) -> np.ndarray:
    d = pos[:, None, :] - roads[..., 0:2]
    along = d[..., 0] * roads[..., 2] + d[..., 1] * roads[..., 3]
    across = d[..., 1] * roads[..., 2] - d[..., 0] * roads[..., 3]
    out_along = np.maximum(np.abs(along) - roads[..., 4], F32(0))
    out_across = np.maximum(np.abs(across) - roads[..., 5], F32(0))
    touches = out_along * out_along + out_across * out_across <= F32(radius * radius)
    return (touches & (roads[..., 4] >= F32(0))).any(axis=-1)


def pedestrian_step(run: NumpyRun, points, n_points, n_spawn_points, roads, dt,
                    config: SimConfig, frame: int):
    """The walkers' frame `frame` around the car where it now is (pedestrians reaching an exit
    leave, late ones appear); returns the contact gap f32[P] (inf for those not in the scene)."""
    vp, wp = config.vehicle, config.walkers
    pos, dest, leg, act = run.ped_pos, run.ped_dest, run.ped_leg, run.ped_active
    group = run.ped_group
    delta = dest - pos
    dist = np.sqrt(np.sum(delta * delta, axis=-1))
    reach = run.ped_speed * dt
    arrives = dist <= reach
    frac = np.where(arrives, F32(1.0), reach / np.maximum(dist, F32(1e-6)))
    moved = (pos + delta * frac[:, None]).astype(F32)
    gap_here, gap_moved = _body_gap(pos, run, vp), _body_gap(moved, run, vp)
    mine = roads[group]  # f32[P, R, 6]: the carriageways of each one's group
    entering = ~_on_road(pos, mine, 0.3) & _on_road(moved, mine, 0.3)
    at_kerb = act & entering & (gap_here <= F32(wp.check_distance_m))
    kept_off = act & (gap_moved < F32(wp.body_clearance_m)) & (gap_moved < gap_here)
    wait_s = np.where(at_kerb, run.ped_wait_s + dt, F32(0)).astype(F32)
    gives_up = at_kerb & (wait_s >= F32(wp.timeout_s))
    hold = at_kerb | kept_off
    walks = act & ~hold
    arrived = walks & arrives
    leaves = arrived & (destination_index(run.ped_seed, leg, n_points[group])
                        >= n_spawn_points[group])
    turn = arrived | kept_off | gives_up
    leg = leg + turn.astype(np.uint32)
    nxt = points[group, destination_index(run.ped_seed, leg, n_points[group])]
    run.ped_pos = np.where(walks[:, None], moved, pos).astype(F32)
    run.ped_dest = np.where(turn[:, None], nxt, dest).astype(F32)
    run.ped_leg, run.ped_waiting = leg, hold
    run.ped_wait_s = np.where(gives_up, F32(0), wait_s).astype(F32)
    run.ped_present = run.ped_present & ~leaves
    run.ped_active = run.ped_present & (run.ped_appear_frame <= frame)
    gap = np.where(walks, gap_moved, gap_here)
    return np.where(run.ped_active, gap, F32(np.inf)).astype(F32)
