"""Pictures: the town map with its paths and landmarks, and a replay of one Monte Carlo run.

Everything is drawn from the model's own geometry: each road is the carriageway rectangle that
the walkers' kerb check uses (:func:`crowdsim.rollout.town_roads`, rows of
:func:`crowdsim.world.segment_road`), kerbs are that surface's edges, the car is its body box
(``VehicleParams.length_m`` x ``width_m`` at its heading), and each walker is coloured by what
the walker model (:mod:`crowdsim.pedestrians`) has it do: walk on the sidewalk, wait at the
kerb, cross on the carriageway, or walk on after it gave up waiting. Beside the map, the grid the
controller sees (:mod:`crowdsim.observation`). :class:`ReplayView` draws one frame of a
:func:`record_run` record; the GIF (:func:`save_traversal_gif`) and the single frame
(:func:`save_frame_png`) both go through it.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import PillowWriter  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle, Patch, Polygon  # noqa: E402

from crowdsim import pedestrians as ped_lib  # noqa: E402
from crowdsim import rollout  # noqa: E402
from crowdsim.atomic import atomic_path, save_figure  # noqa: E402
from crowdsim.demand import Demand, day_index, load_demand, time_index  # noqa: E402
from crowdsim.driver import make_rule_based_driver  # noqa: E402
from crowdsim.observation import OCCUPANCY, REL_SPEED, ObsConfig, footprint_mask, observe  # noqa: E402
from crowdsim.town import Town  # noqa: E402

PATH_COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange")
KIND_COLOURS = {
    "commercial": "#1f77b4",
    "mall": "#d62728",
    "residential": "#2ca02c",
    "bazaar": "#ff7f0e",
    "parking": "#7f7f7f",
}
ASPHALT, KERB, SIDEWALK = "#a3a3a3", "#262626", "#f3efe4"
CAR_COLOUR = "#1a3a8f"

# Walker states of the replay (:func:`walker_states`), in drawing order.
SIDEWALK_WALKING, KERB_WAITING, ON_CARRIAGEWAY, GAVE_UP = 0, 1, 2, 3
STATE_NAMES = (
    "walking on the sidewalk",
    "waiting at the kerb",
    "on the carriageway",
    "gave up waiting, walks on",
)
STATE_COLOURS = ("#2e8b57", "#ffd000", "#e8118a", "#7a4a1c")

VIEW_HALF_M = (40.0, 30.0)  # the replay's map window around the car, x and y (metres)


def rectangle_corners(centre, direction, half_length, half_width) -> np.ndarray:
    """f64[4, 2]: corners of a rectangle at `centre` f[2] (metres) whose long axis points
    along the unit vector `direction` f[2], counter-clockwise from rear right."""
    c = np.asarray(centre, np.float64)
    u = np.asarray(direction, np.float64)
    v = np.array([-u[1], u[0]])  # to the left
    return np.array([c - half_length * u - half_width * v, c + half_length * u - half_width * v,
                     c + half_length * u + half_width * v, c - half_length * u + half_width * v])


def carriageway_corners(roads) -> list[np.ndarray]:
    """The corners f64[4, 2] of each carriageway row f32[R, 6] (the model's rectangles: centre
    x, y, unit direction x, y, half length, half width; rows holding nothing are skipped)."""
    return [rectangle_corners(r[0:2], r[2:4], r[4], r[5]) for r in np.asarray(roads) if r[4] >= 0]


def draw_roads(town: Town, ax, kerb_lw: float = 2.0, centre_lw: float = 1.0):
    """Draw the town's carriageways as the walker model has them, on `ax`.

    Each rectangle of :func:`crowdsim.rollout.town_roads` is filled: a road (two lanes of
    ``town.lane_width_m``) or a fillet of a turn (where the car's body sweeps past the road's
    kerbs). The kerbs are the edges of the union of those rectangles (each outline is drawn
    under every fill, so only the part outside the surface shows and overlapping rectangles read
    as one junction), and a dashed centre line separates each road's lanes, cut where it crosses
    another carriageway (:func:`crowdsim.pedestrians.on_carriageway`).
    """
    roads = rollout.town_roads(town)
    corners = carriageway_corners(roads)
    for c in corners:  # the outlines: half of each line lies outside its rectangle
        ax.add_patch(Polygon(c, closed=True, facecolor=KERB, edgecolor=KERB, lw=2 * kerb_lw,
                             joinstyle="miter", zorder=0.1, gid="kerb"))
    for c in corners:
        ax.add_patch(Polygon(c, closed=True, facecolor=ASPHALT, edgecolor="none", zorder=0.2,
                             gid="carriageway"))
    for i, (a, b) in enumerate(town.roads):
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / 0.25)) + 1)
        pts = np.linspace(a, b, n)
        others = np.delete(roads, i, axis=0)
        cut = np.asarray(ped_lib.on_carriageway(pts, others)) if len(others) else np.zeros(n, bool)
        line = np.where(cut[:, None], np.nan, pts)
        ax.plot(line[:, 0], line[:, 1], color="w", lw=centre_lw, ls=(0, (6, 5)), zorder=0.3,
                gid="centre_line")


def draw_town(town: Town, ax=None, paths=True, spawn_points=True, landmark_size: float = 160.0,
              kerb_lw: float = 0.8):
    """Draw roads (carriageways to scale, kerbs `kerb_lw` points wide, centre lines), paths
    (True: all, or a list of names), landmarks (numbered, coloured by kind), start and end on
    `ax`."""
    ax = ax or plt.gca()
    ax.set_facecolor(SIDEWALK)
    draw_roads(town, ax, kerb_lw=kerb_lw, centre_lw=min(1.0, kerb_lw))
    names = town.path_names if paths is True else tuple(paths or ())
    for i, p in enumerate(town.paths):
        if p.name in names:
            wp = p.waypoints
            ax.plot(wp[:, 0], wp[:, 1], color=PATH_COLOURS[i % 5], lw=2, zorder=2,
                    label=f"path {p.name} ({p.length_m:.0f} m)")
    for lm in town.landmarks:
        c = KIND_COLOURS[lm.kind]
        if spawn_points:
            ax.scatter(lm.spawn_points[:, 0], lm.spawn_points[:, 1], s=4, color=c, zorder=3)
        ax.scatter(*lm.position, s=landmark_size, color=c, edgecolor="k", zorder=4)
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


def walker_states(on_road, wait_s, waiting, leg, *, fps: int, timeout_s: float,
                  wait_s_before=None) -> np.ndarray:
    """i8[F, P]: the state of each walker in each of F consecutive frames (module constants).

    on_road bool[F, P]: on a carriageway (:func:`crowdsim.pedestrians.on_carriageway` of its
    position and roads); wait_s f32[F, P], waiting bool[F, P], leg u32[F, P]: the walker
    fields after each frame; fps: frames per second; timeout_s: ``WalkerParams.timeout_s``;
    wait_s_before f32[P]: ``wait_s`` before the first frame (default 0). The walker model
    (:func:`crowdsim.pedestrians.step`) counts ``wait_s`` up only while the walker stands at the
    kerb for the car, and at ``timeout_s`` gives up: it stands (``waiting``), its wait is reset to
    0, and it walks to its next destination (a new leg). So a walker is

    - ON_CARRIAGEWAY when on the road (it never yields there),
    - KERB_WAITING while wait_s > 0,
    - GAVE_UP on the frame it gives up and on the leg it walks after, unless it waits again,
    - SIDEWALK_WALKING otherwise (also a walker that stops a moment to keep off the car body).
    """
    on_road, waiting = np.asarray(on_road, bool), np.asarray(waiting, bool)
    wait_s = np.asarray(wait_s, np.float32)
    leg = np.asarray(leg).astype(np.int64)
    before = np.zeros(wait_s.shape[1:], np.float32) if wait_s_before is None else wait_s_before
    prev = np.concatenate([np.asarray(before, np.float32)[None], wait_s[:-1]])
    # the model's own test, in float32: wait_s + dt >= timeout_s at the kerb
    timed_out = (prev + np.float32(1.0 / fps)) >= np.float32(timeout_s)
    gives_up = waiting & (wait_s == 0.0) & timed_out
    last_given_up_leg = np.maximum.accumulate(np.where(gives_up, leg, -1), axis=0)
    state = np.full(on_road.shape, SIDEWALK_WALKING, np.int8)
    state[last_given_up_leg == leg] = GAVE_UP
    state[wait_s > 0.0] = KERB_WAITING
    state[on_road] = ON_CARRIAGEWAY
    return state


def contact_events(touching, fps: int):
    """(frame i64[C], slot i64[C], time f64[C] s) of each contact: a pedestrian that starts
    touching the car (``touching`` bool[F, P] after each frame; nobody touches before the
    first), as the engine counts collisions."""
    touching = np.asarray(touching, bool)
    prev = np.concatenate([np.zeros_like(touching[:1]), touching[:-1]])
    frame, slot = np.nonzero(touching & ~prev)
    return frame, slot, (frame + 1) / fps


@functools.lru_cache(maxsize=8)
@functools.lru_cache(maxsize=8)
def _grid_program(obs_config: ObsConfig, length_m: float, width_m: float):
    """jit: the controller's grids f32[K, L, rows, cols] of K recorded frames."""
    footprint = footprint_mask(obs_config, length_m, width_m)

    def grids(cars, pos, dest, active, waiting, peds, route):
        def one(car, pos, dest, active, waiting):
            p = peds.replace(pos=pos, dest=dest, active=active, waiting=waiting)
            return observe(car, p, obs_config, footprint, route).grid

        return jax.vmap(one)(cars, pos, dest, active, waiting)

    return jax.jit(grids)


_init_run = jax.jit(rollout.init_run)  # one program for every replay's draw


@functools.lru_cache(maxsize=4)
def _rule_driver(config: rollout.SimConfig):
    """The rule driver of `config`, one object per config (so its replays share a program)."""
    return make_rule_based_driver(config.rule_driver, config.vehicle)


def _frame_record(c, scene):
    """What a replay keeps of each frame (the carry after the frame, in `scene`)."""
    p = c.peds
    return {"car": c.car, "pos": p.pos, "dest": p.dest, "active": p.active,
            "waiting": p.waiting, "wait_s": p.wait_s, "leg": p.leg, "touching": c.touching,
            "on_road": ped_lib.on_carriageway(p.pos, ped_lib.carriageways(p, scene))}


@functools.lru_cache(maxsize=16)
def _replay_program(structure, config: rollout.SimConfig, n_slots: int, n_seconds: int):
    """jit: (car, peds, scene, driver leaves) -> (end carry, per-frame records [S, fps, ...],
    start crowd), one compiled program per driver structure (as the engine's,
    :func:`crowdsim.rollout.driver_parts`), config and shape, shared by every replay of
    them."""

    def replay(car, peds, scene, leaves):
        driver = rollout.rebuild_driver(structure, leaves)
        peds = rollout.compact(peds, n_slots)

        def second(c, _):
            return rollout.play_second_recorded(c, scene, driver, config,
                                                lambda c2: _frame_record(c2, scene))

        end, frames = jax.lax.scan(second, rollout.start_carry(car, peds), None,
                                   length=n_seconds)
        return end, frames, peds

    return jax.jit(replay)


def record_run(key, town: Town, path: str, day, time, *, seconds: float | None = None,
               every: int = 3, demand: Demand | None = None,
               config: rollout.SimConfig | None = None, driver=None,
               obs_config: ObsConfig | None = None, grids: bool = True) -> dict:
    """Replay one Monte Carlo run and keep every `every`-th frame for drawing.

    `key` is the run's own key (:func:`crowdsim.rollout.run_key` of the simulation's key, the
    traversal's index in its grid and the run's index): the replay is that run of
    :func:`crowdsim.rollout.simulate_traversals` with the same `driver` (default: the rule
    driver), its crowd compacted to the engine's slots and stepped by the engine's
    :func:`crowdsim.rollout.play_second_recorded`, so it meets the same crowd and counts the
    same collisions. It lasts `seconds` (default: the engine's horizon), cut one second after
    the car arrives. `obs_config` is the grid recorded beside it (default: the driver's
    ``obs_config``, else the paper's).

    Returns NumPy arrays over F kept frames and P pedestrian slots: "car_xy" f32[F, 2],
    "car_yaw" f32[F], "car_speed" f32[F], "ped_xy" f32[F, P, 2], "active" bool[P] (in the
    scene at the start); "collisions" (pedestrians that started touching the car, as the engine
    counts them), "arrived" (bool), "duration_s" (seconds driven), "fps" (kept frames per
    second), "near_radius_m"; and for drawing: "t_s" f64[F] (seconds after the start),
    "ped_active" bool[F, P], "ped_state" i8[F, P] (:func:`walker_states`), "touching" bool[F, P],
    the contacts "contact_t_s" f64[C], "contact_frame" i64[C] (the first kept frame at or after
    it), "contact_xy" f32[C, 2] (the walker), "contact_car_xy" f32[C, 2], "contact_car_yaw"
    f32[C]; "grid" f16[F, L, rows, cols] (the controller's grid, :func:`observe`; None with
    ``grids=False``, for callers that do not draw),
    "obs_config", "footprint" bool[rows, cols]; "car_length_m", "car_width_m", "path", "day",
    "time".
    """
    config = config or rollout.SimConfig()
    driver = driver or _rule_driver(config)
    obs_config = obs_config or getattr(driver, "obs_config", None) or ObsConfig()
    world = rollout.build_world(town, demand or load_demand(), config)
    p_i = town.path_names.index(path)
    car, peds, scene = _init_run(key, p_i, day_index(day), time_index(time), world)
    n_slots = rollout.slot_bucket(int(np.asarray(peds.active).sum()))
    horizon = rollout.horizon_seconds(town, config)
    n_seconds = horizon if seconds is None else max(1, min(horizon, math.ceil(seconds)))

    structure, leaves = rollout.driver_parts(driver)
    end, frames, peds0 = _replay_program(structure, config, n_slots, n_seconds)(car, peds, scene,
                                                                                 leaves)
    h = jax.tree.map(lambda x: np.asarray(x).reshape((-1,) + x.shape[2:]), frames)
    arrived = h["car"].arrived
    n_frames = len(arrived) if not arrived.any() else min(
        len(arrived), int(np.argmax(arrived)) + config.fps)
    h = jax.tree.map(lambda x: x[:n_frames], h)
    keep = np.arange(0, n_frames, every)
    states = walker_states(h["on_road"], h["wait_s"], h["waiting"], h["leg"], fps=config.fps,
                           timeout_s=config.walkers.timeout_s)
    c_frame, c_slot, c_time = contact_events(h["touching"], config.fps)
    kept = jax.tree.map(lambda x: x[keep], h)
    vehicle = config.vehicle
    grid = None if not grids else _grid_program(obs_config, vehicle.length_m, vehicle.width_m)(
        kept["car"], kept["pos"], kept["dest"], kept["active"], kept["waiting"], peds0,
        scene.route)
    return {
        "car_xy": kept["car"].pos, "car_yaw": kept["car"].yaw, "car_speed": kept["car"].speed,
        "ped_xy": kept["pos"], "active": np.asarray(peds0.active),
        "fps": config.fps / every, "near_radius_m": config.near_radius_m,
        "collisions": int(end.collisions), "arrived": bool(end.car.arrived),
        "duration_s": float(end.frames) / config.fps,
        "t_s": (keep + 1) / config.fps,
        "ped_active": kept["active"], "ped_state": states[keep], "touching": kept["touching"],
        "contact_t_s": c_time, "contact_frame": -(-c_frame // every),
        "contact_xy": h["pos"][c_frame, c_slot], "contact_car_xy": h["car"].pos[c_frame],
        "contact_car_yaw": h["car"].yaw[c_frame],
        "grid": None if grid is None else np.asarray(grid, np.float16), "obs_config": obs_config,
        "footprint": footprint_mask(obs_config, vehicle.length_m, vehicle.width_m),
        "car_length_m": vehicle.length_m, "car_width_m": vehicle.width_m,
        "path": path, "day": day, "time": time,
    }


def _grid_extent(cfg: ObsConfig):
    """imshow extent (left, right, bottom, top) of the grid in the car's frame: metres to the
    car's right across, metres ahead up (row 0, the farthest ahead, on top; column 0, the
    leftmost, on the left)."""
    return (-0.5 * cfg.width_m, 0.5 * cfg.width_m, cfg.ahead_m - cfg.length_m, cfg.ahead_m)


def _footprint_box(cfg: ObsConfig, footprint: np.ndarray):
    """(x0, y0, w, h) of the ego footprint's cells in :func:`_grid_extent` coordinates."""
    rows, cols = np.nonzero(footprint)
    x0 = -0.5 * cfg.width_m + cols.min() * cfg.cell_m
    y0 = cfg.ahead_m - (rows.max() + 1) * cfg.cell_m
    width = (cols.max() - cols.min() + 1) * cfg.cell_m
    return x0, y0, width, (rows.max() - rows.min() + 1) * cfg.cell_m


class ReplayView:
    """One replay figure of a :func:`record_run` record: the map around the car (carriageways,
    kerbs, the car's body, walkers coloured by state, contacts) and the controller's grid beside
    it. :meth:`show` puts kept frame f in it; the GIF and the PNG both draw through it.

    Artists carry gids for reading back: "carriageway" and "kerb" polygons (one per road
    rectangle), "car" (the body) and "car_front" polygons, "walkers_<state>" scatters,
    "contacts" scatter.
    """

    def __init__(self, town: Town, rec: dict, title: str = ""):
        self.town, self.rec = town, rec
        self.fig = fig = plt.figure(figsize=(11.5, 5.5))
        outer = fig.add_gridspec(1, 2, width_ratios=[1.45, 1.0], left=0.055, right=0.96,
                                 bottom=0.08, top=0.93, wspace=0.1)
        self.map_ax = ax = fig.add_subplot(outer[0])
        right = outer[1].subgridspec(2, 2, height_ratios=[1.0, 0.36], hspace=0.25, wspace=0.08)
        self.occ_ax = fig.add_subplot(right[0, 0])
        self.speed_ax = fig.add_subplot(right[0, 1])
        self.legend_ax = fig.add_subplot(right[1, :])
        self.legend_ax.axis("off")
        fig.suptitle(title, fontsize=11)

        draw_town(town, ax, paths=[rec["path"]] if "path" in rec else True, spawn_points=False,
                  landmark_size=110.0, kerb_lw=1.8)
        for line in ax.lines:
            if line.get_label().startswith("path"):
                line.set(lw=1.2, alpha=0.6, ls=(0, (1, 1.5)))
        self._ring = Circle((0, 0), rec["near_radius_m"], fill=False, color=CAR_COLOUR, ls="--",
                            lw=0.8, alpha=0.6, zorder=7)
        ax.add_patch(self._ring)
        self._roi = Polygon(np.zeros((4, 2)), closed=True, fill=False, ec=CAR_COLOUR, lw=1.0,
                            ls=(0, (4, 2)), zorder=7, gid="grid_roi")
        ax.add_patch(self._roi)
        self._car = Polygon(np.zeros((4, 2)), closed=True, fc=CAR_COLOUR, ec="k", lw=0.8,
                            zorder=9, gid="car")
        self._front = Polygon(np.zeros((3, 2)), closed=True, fc="w", ec="none", zorder=10,
                              gid="car_front")
        ax.add_patch(self._car)
        ax.add_patch(self._front)
        self._walkers = [
            ax.scatter([], [], s=34, color=c, edgecolor="k", linewidths=0.6, zorder=8,
                       label=name, gid=f"walkers_{k}")
            for k, (name, c) in enumerate(zip(STATE_NAMES, STATE_COLOURS))
        ]
        self._contacts = ax.scatter([], [], marker="X", s=170, color="red", edgecolor="k",
                                    linewidths=1.0, zorder=11, gid="contacts")
        self._contact_labels = [
            ax.annotate(f"contact {t:.1f} s", xy, xytext=(8, -16), textcoords="offset points",
                        fontsize=8, weight="bold", color="darkred", zorder=12, visible=False,
                        annotation_clip=True, bbox=dict(fc="w", ec="darkred", lw=0.6, alpha=0.85))
            for t, xy in zip(rec["contact_t_s"], rec["contact_xy"])
        ]
        self._label = ax.text(0.01, 0.99, "", transform=ax.transAxes, va="top", fontsize=8.5,
                              bbox=dict(fc="w", ec="none", alpha=0.8), zorder=13)
        ax.set_xlabel("x (m)", fontsize=9)
        ax.set_ylabel("y (m)", fontsize=9)
        ax.tick_params(labelsize=8)

        cfg, footprint = rec["obs_config"], rec["footprint"]
        ext = _grid_extent(cfg)
        blank = np.zeros(footprint.shape)
        self._occ = self.occ_ax.imshow(
            blank, cmap=ListedColormap(["w", "k", CAR_COLOUR]), vmin=-0.5, vmax=2.5,
            extent=ext, interpolation="nearest")
        self._speed = self.speed_ax.imshow(blank, cmap="viridis", vmin=0.0, vmax=12.0,
                                           extent=ext, interpolation="nearest")
        cb = fig.colorbar(self._speed, cax=self.speed_ax.inset_axes([1.05, 0.0, 0.07, 1.0]))
        cb.ax.tick_params(labelsize=7)
        box = _footprint_box(cfg, footprint)
        for gax, name in ((self.occ_ax, f"occupancy (layer {OCCUPANCY})"),
                          (self.speed_ax, f"relative speed, m/s (layer {REL_SPEED})")):
            gax.add_patch(plt.Rectangle(box[:2], box[2], box[3], fill=False, ec=CAR_COLOUR,
                                        lw=1.2))
            gax.set_title(name, fontsize=8.5)
            gax.set_xlabel("right of car (m)", fontsize=7.5)
            gax.tick_params(labelsize=7)
            gax.set_xticks([-5, 0, 5])
            gax.set_yticks([-4, 0, 4, 8, 12, 16])
        self.occ_ax.set_ylabel("ahead of car (m)", fontsize=7.5)
        self.speed_ax.set_yticklabels([])

        handles = [Patch(fc=ASPHALT, ec=KERB, lw=1.5, label="carriageway (2 lanes), kerb"),
                   Patch(fc=SIDEWALK, ec="0.6", lw=0.5, label="sidewalk (off the carriageway)"),
                   Patch(fc=CAR_COLOUR, ec="k", label="car (white: its front)"),
                   Line2D([], [], color=CAR_COLOUR, ls=(0, (4, 2)), lw=1.0,
                          label="area the grid shows"),
                   Line2D([], [], color="red", marker="X", mec="k", ms=9, lw=0,
                          label="contact (with its time)"),
                   *self._walkers]
        self.legend_ax.legend(handles=handles, loc="center", ncol=2, fontsize=7.5,
                              frameon=False, handlelength=1.6, columnspacing=1.0)
        self.legend_ax.text(0.5, -0.08, "grid: the car's view, heading up; black / coloured: "
                            "a walker's cell; blue box: the car's cells",
                            transform=self.legend_ax.transAxes, ha="center", fontsize=7.5)

    def show(self, f: int):
        """Put kept frame `f` of the record in the figure; returns the artists changed."""
        rec = self.rec
        xy, yaw = np.asarray(rec["car_xy"][f], np.float64), float(rec["car_yaw"][f])
        u = np.array([math.cos(yaw), math.sin(yaw)])
        half_l, half_w = 0.5 * rec["car_length_m"], 0.5 * rec["car_width_m"]
        self._car.set_xy(rectangle_corners(xy, u, half_l, half_w))
        v = np.array([-u[1], u[0]])
        tip, base = xy + (half_l - 0.25) * u, xy + (half_l - 1.6) * u
        self._front.set_xy(np.array([tip, base + 0.65 * half_w * v, base - 0.65 * half_w * v]))
        self._ring.center = tuple(xy)
        cfg = rec["obs_config"]
        ahead, behind = cfg.ahead_m, cfg.length_m - cfg.ahead_m
        self._roi.set_xy(rectangle_corners(xy + 0.5 * (ahead - behind) * u, u,
                                           0.5 * cfg.length_m, 0.5 * cfg.width_m))

        act = rec["ped_active"][f]
        pos, state = rec["ped_xy"][f], rec["ped_state"][f]
        for k, sc in enumerate(self._walkers):
            sc.set_offsets(pos[act & (state == k)].reshape(-1, 2))
        seen = rec["contact_frame"] <= f
        self._contacts.set_offsets(rec["contact_xy"][seen].reshape(-1, 2))
        for lab, s in zip(self._contact_labels, seen):
            lab.set_visible(bool(s))

        near = act & (np.linalg.norm(pos - xy, axis=1) <= rec["near_radius_m"])
        counts = np.bincount(state[near], minlength=len(STATE_NAMES))
        self._label.set_text(
            f"t = {rec['t_s'][f]:5.1f} s   speed {rec['car_speed'][f]:4.1f} m/s   "
            f"contacts so far: {int(seen.sum())}\n"
            f"within {rec['near_radius_m']:.0f} m: {int(near.sum())} walkers, "
            f"{counts[KERB_WAITING]} waiting, {counts[ON_CARRIAGEWAY]} on the carriageway, "
            f"{counts[GAVE_UP]} gave up")
        hx, hy = VIEW_HALF_M
        self.map_ax.set_xlim(xy[0] - hx, xy[0] + hx)
        self.map_ax.set_ylim(xy[1] - hy, xy[1] + hy)

        grid = np.asarray(rec["grid"][f], np.float32)
        occ = (grid[OCCUPANCY] > 0.5).astype(np.float32)
        occ[rec["footprint"]] = 2.0
        self._occ.set_data(occ)
        walker = (grid[OCCUPANCY] > 0.5) & (~rec["footprint"] | (grid[REL_SPEED] > 0.0))
        self._speed.set_data(np.where(walker, grid[REL_SPEED], np.nan))
        return [self._car, self._front, self._ring, self._roi, *self._walkers, self._contacts,
                *self._contact_labels, self._label, self._occ, self._speed]

    def close(self):
        plt.close(self.fig)


def save_frame_png(town: Town, rec: dict, frame: int, path: str | Path, title: str = "",
                   dpi: int = 100) -> Path:
    """Write kept frame `frame` of a recorded run (:func:`record_run`) as a PNG, atomically."""
    view = ReplayView(town, rec, title)
    try:
        view.show(frame)
        save_figure(view.fig, path, dpi=dpi)
    finally:
        view.close()
    return Path(path)


def save_traversal_gif(town: Town, rec: dict, path: str | Path, title: str = "") -> Path:
    """Animate a recorded run (:func:`record_run`: the map around the car and the controller's
    grid, frame by frame) into a GIF, atomically."""
    view = ReplayView(town, rec, title)
    writer = PillowWriter(fps=int(round(rec["fps"])))
    try:
        with atomic_path(path) as tmp, writer.saving(view.fig, tmp, view.fig.dpi):
            for f in range(len(rec["car_xy"])):  # one draw per frame (an animation draws two)
                view.show(f)
                writer.grab_frame()
    finally:
        view.close()
    return Path(path)
