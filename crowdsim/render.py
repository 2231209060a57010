"""Pictures: the town map with its paths and landmarks, and an animated traversal."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402

from crowdsim import rollout  # noqa: E402
from crowdsim.atomic import atomic_path, save_figure  # noqa: E402
from crowdsim.demand import Demand, day_index, load_demand, time_index  # noqa: E402
from crowdsim.driver import make_rule_based_driver  # noqa: E402
from crowdsim.town import Town  # noqa: E402

PATH_COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange")
KIND_COLOURS = {
    "commercial": "#1f77b4",
    "mall": "#d62728",
    "residential": "#2ca02c",
    "bazaar": "#ff7f0e",
    "parking": "#7f7f7f",
}


def draw_town(town: Town, ax=None, paths=True, spawn_points=True):
    """Draw roads, paths, landmarks (numbered, coloured by kind), start and end on `ax`."""
    ax = ax or plt.gca()
    for a, b in town.roads:
        ax.plot([a[0], b[0]], [a[1], b[1]], color="#d9d9d9", lw=6, solid_capstyle="butt",
                zorder=0)
    if paths:
        for i, p in enumerate(town.paths):
            wp = p.waypoints
            ax.plot(wp[:, 0], wp[:, 1], color=PATH_COLOURS[i % 5], lw=2, zorder=2,
                    label=f"path {p.name} ({p.length_m:.0f} m)")
    for lm in town.landmarks:
        c = KIND_COLOURS[lm.kind]
        if spawn_points:
            ax.scatter(lm.spawn_points[:, 0], lm.spawn_points[:, 1], s=4, color=c, zorder=3)
        ax.scatter(*lm.position, s=160, color=c, edgecolor="k", zorder=4)
        ax.annotate(str(lm.id), lm.position, ha="center", va="center", fontsize=7,
                    color="w", weight="bold", zorder=5)
    ax.scatter(*town.start, marker="*", s=220, color="gold", edgecolor="k", zorder=6,
               label="start")
    ax.scatter(*town.end, marker="X", s=160, color="k", zorder=6, label="end")
    for kind, c in KIND_COLOURS.items():
        ax.scatter([], [], s=60, color=c, edgecolor="k", label=kind)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return ax


def save_town_png(town: Town, path: str | Path) -> Path:
    """Write the town map as a PNG (atomically)."""
    fig, ax = plt.subplots(figsize=(9, 7))
    draw_town(town, ax)
    ax.set_title(f"{town.name}: paths and landmarks")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)
    return Path(path)


_init_run = jax.jit(rollout.init_run)  # one program for every replay's draw


def record_run(key, town: Town, path: str, day, time, *, seconds: float | None = None,
               every: int = 3, demand: Demand | None = None,
               config: rollout.SimConfig | None = None, driver=None) -> dict:
    """Replay one Monte Carlo run and keep every `every`-th frame for drawing.

    `key` is the run's own key (:func:`crowdsim.rollout.run_key` of the simulation's key, the
    traversal's index in its grid and the run's index): the replay is that run of
    :func:`crowdsim.rollout.simulate_traversals` with the same `driver` (default: the rule
    driver), its crowd compacted to the engine's slots and stepped by the engine's
    :func:`crowdsim.rollout.play_second_recorded`, so it meets the same crowd and counts the
    same collisions. It lasts `seconds` (default: the engine's horizon), cut one second after
    the car arrives.

    Returns NumPy arrays: car xy f32[F, 2], car yaw f32[F], car speed f32[F], pedestrian xy
    f32[F, P, 2], active bool[P]; and "collisions" (pedestrians that started touching the
    car, as the engine counts them), "arrived" (bool), "duration_s" (seconds driven).
    """
    config = config or rollout.SimConfig()
    driver = driver or make_rule_based_driver(config.rule_driver, config.vehicle)
    world = rollout.build_world(town, demand or load_demand(), config)
    p_i = town.path_names.index(path)
    car, peds, scene = _init_run(key, p_i, day_index(day), time_index(time), world)
    n_slots = rollout.slot_bucket(int(np.asarray(peds.active).sum()))
    horizon = rollout.horizon_seconds(town, config)
    n_seconds = horizon if seconds is None else max(1, min(horizon, math.ceil(seconds)))

    def replay(car, peds, scene):
        peds = rollout.compact(peds, n_slots)

        def second(c, _):
            return rollout.play_second_recorded(
                c, scene, driver, config, lambda f: (f.car.pos, f.car.yaw, f.car.speed,
                                                     f.peds.pos, f.car.arrived))

        end, frames = jax.lax.scan(second, rollout.start_carry(car, peds), None,
                                   length=n_seconds)
        return end, frames, peds.active

    end, frames, active = jax.jit(replay)(car, peds, scene)
    xy, yaw, speed, ped_xy, arrived = (np.concatenate(np.asarray(x)) for x in frames)
    n_frames = len(xy) if not arrived.any() else min(
        len(xy), int(np.argmax(arrived)) + config.fps)
    keep = slice(0, n_frames, every)
    return {
        "car_xy": xy[keep], "car_yaw": yaw[keep], "car_speed": speed[keep],
        "ped_xy": ped_xy[keep], "active": np.asarray(active),
        "fps": config.fps / every, "near_radius_m": config.near_radius_m,
        "collisions": int(end.collisions), "arrived": bool(end.car.arrived),
        "duration_s": float(end.frames) / config.fps,
    }


def save_traversal_gif(town: Town, rec: dict, path: str | Path, title: str = "") -> Path:
    """Animate a recorded run (car, its near radius, pedestrians) into a GIF, atomically."""
    fig, ax = plt.subplots(figsize=(7, 6))
    draw_town(town, ax, spawn_points=False)
    act = rec["active"]
    peds = ax.scatter([], [], s=6, color="k", zorder=7)
    (car_line,) = ax.plot([], [], color="m", lw=3, zorder=8)
    ring = plt.Circle((0, 0), rec["near_radius_m"], fill=False, color="m", ls="--", zorder=8)
    ax.add_patch(ring)
    label = ax.text(0.02, 0.98, "", transform=ax.transAxes, va="top", fontsize=9)

    def update(f):
        x, y = rec["car_xy"][f]
        yaw = rec["car_yaw"][f]
        d = 2.25 * np.array([np.cos(yaw), np.sin(yaw)])
        car_line.set_data([x - d[0], x + d[0]], [y - d[1], y + d[1]])
        ring.center = (x, y)
        peds.set_offsets(rec["ped_xy"][f][act])
        near = np.sum(np.linalg.norm(rec["ped_xy"][f][act] - [x, y], axis=1) <= 20.0)
        label.set_text(f"t = {f / rec['fps']:5.1f} s   speed {rec['car_speed'][f]:4.1f} m/s   "
                       f"within 20 m: {near}")
        ax.set_xlim(x - 60, x + 60)
        ax.set_ylim(y - 45, y + 45)
        return peds, car_line, ring, label

    ax.set_title(title)
    anim = FuncAnimation(fig, update, frames=len(rec["car_xy"]), blit=False)
    with atomic_path(path) as tmp:
        anim.save(tmp, writer=PillowWriter(fps=int(round(rec["fps"]))))
    plt.close(fig)
    return Path(path)
