"""Why the car hits walkers: every collision of a driver, in town runs and intersection episodes,
sorted into the policy's fault, the speed choice's fault, or something else.

For each contact (a walker that starts touching the car, as the engine counts collisions) at
recorded frame ``f_c`` (frame k is the state after k + 1 steps of 1 / fps s), scan back from the
contact for the earliest frame ``t0`` of the unbroken stretch, ending at the contact, in which
the walker was in the scene and

- in the controller's grid: its centre lies inside the ego-centric grid of
  :mod:`crowdsim.observation` (``grid_config`` of the controller: rows ``0 <= floor((ahead_m -
  x) / cell_m) < n_rows``, columns ``0 <= floor((width_m / 2 - y) / cell_m) < n_cols``, x ahead
  and y to the left in the car frame at that frame), and
- in the car's swept path: its centre at frame t lies within ``crowdsim.pedestrians.RADIUS_M``
  of one of the car's body boxes (``VehicleParams.length_m`` x ``width_m`` at the recorded pose)
  of frames t .. f_c (the region the body sweeps until the contact, inflated by the walker's
  radius). At the contact frame itself the walker touches the body, so it is in the path there.

With ``lead = (f_c - t0) / fps`` and the stopping time ``speed(t0) / brake_max + decision_s``
(``speed(t0)`` the car's speed at t0, ``brake_max`` the full brake of ``VehicleParams``, 6 m/s^2,
``decision_s`` the driver's decision interval, its ``frames_per_decision`` / fps: 1 / 15 s for
the controller (its ``decision_frames``) and the rule driver, which decide every frame, 3 / 15 s
for the guide, held for the controller's training interval as in training):

- (a) AVOIDABLE, the policy's fault: ``lead >= stopping time``: the walker was in view and in
  the way early enough to stop in time;
- (b) SPEED, the speed choice's fault: ``0 < lead < stopping time``: it came into the way (in
  view) within the stopping distance of the speed the car had;
- (c) OTHER: no frame before the contact (``t0 = f_c``, lead 0): it was never in the way before
  it touched the car (a walker walking into the car's side), or not in the grid at contact.

Beside the class each collision records where the walker stood at contact (on a carriageway of
its scene or not, by the walker model's own test, :func:`crowdsim.pedestrians.on_carriageway`
of its position and its scene's road rectangles), the car's speed at contact, and whether the
contact was at the car's front (the walker's centre ahead of the front bumper in the car frame)
or its side. One NumPy classifier, :func:`classify_contacts`, serves both worlds:

- town: the engine (:func:`crowdsim.simulate_traversals`) finds the runs with a collision; each
  is replayed frame by frame with the engine's own step (:func:`crowdsim.render.record_run`,
  ``every=1``, the run's key :func:`crowdsim.rollout.run_key`), the same run;
- intersections: episode i of a scenario starts from ``fold_in(key(seed), i)`` as in
  :func:`crowdsim.evaluate.evaluate` (the same episodes), the driver deciding every
  ``frames_per_decision`` frames and holding its action in between (as
  :func:`train.evaluate.evaluate_controller` holds the controller's); the frames of every
  episode are recorded in a jitted ``lax.scan`` and those with a collision classified.

Time-outs (town runs that reach the horizon before the car arrives) are replayed the same way
and :func:`stall_profile` says what the car stood still for: of its stopped frames (speed below
``STOPPED_MPS``), how many seconds the nearest walker ahead of the car's centre within
``STALL_NEAR_M`` was walking on the sidewalk, waiting at the kerb, on the carriageway, or had
given up its wait (:func:`crowdsim.render.walker_states`), or nobody was there.

Drivers: ``dqn`` (the shipped controller or ``--checkpoint``), ``rule`` (crowdsim's
time-to-collision driver) and ``guide`` (:func:`train.guide.guide_action`, privileged: it reads
the true state; held for the controller's training interval, ``action_repeat``, and with the
training config's ``guide_gap_m`` / ``guide_predict_s``, as in training; ``--guide-fast`` sets
its cruise speed) and ``cautious`` (the lower throttle of the rule driver and the guide in every
state, held as the guide's: the cautious teacher of :mod:`train.teacher`) and ``lookahead``
(:mod:`train.lookahead`, privileged: the fastest action from which braking stays clear of
every walker in the true world, its plans held for ``action_repeat`` frames, keeping
:data:`train.teacher.LOOKAHEAD_CLEARANCE_M` while the car moves: the look-ahead teacher; with
``--clear-on-road-only`` from the walkers on the carriageway only; ``--clearance`` sets it;
``--reaction-frames N``: its plans hold each action N frames before braking, at least the
decision interval, as ``TrainConfig.lookahead_reaction_frames`` in training),
and the teachers that add
the look-ahead's brakes: ``guide_lookahead`` (the lower throttle of the guide and the
look-ahead) and ``cautious_lookahead`` (of the cautious driver and the look-ahead).
The grid of "in the grid" is always the controller's (``--checkpoint``, default the shipped
one).

Command line (prints the table, writes ``DIR/diagnosis.json`` with one record per collision;
default ``DIR``: ``results/diagnose/DRIVER``)::

    python -m train.diagnose [--driver dqn|rule|guide|cautious|lookahead|guide_lookahead|
                                       cautious_lookahead] [--checkpoint FILE] [--seed S]
                             [--runs R] [--paths A B C] [--days ...] [--times ...]
                             [--episodes N] [--guide-fast M/S] [--guide-yields-at-kerb]
                             [--clear-on-road-only] [--clearance M] [--reaction-frames N]
                             [--out DIR]
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from crowdsim import pedestrians as ped_lib
from crowdsim.driver import DriverInput
from crowdsim.observation import ObsConfig
from crowdsim.vehicle import VehicleParams

VALIDATION_SEED = 20261221  # never the experiment's seed 0
DRIVERS = ("dqn", "rule", "guide", "cautious", "lookahead", "guide_lookahead",
           "cautious_lookahead")
GUIDED = ("guide", "cautious", "guide_lookahead", "cautious_lookahead")  # read the guide
LOOKING = ("lookahead", "guide_lookahead", "cautious_lookahead")  # read the look-ahead
SCENARIOS = ("intersection-3way", "intersection-4way")
AVOIDABLE, SPEED, OTHER = "a", "b", "c"
CLASS_NAMES = {AVOIDABLE: "avoidable (policy)", SPEED: "speed choice", OTHER: "other"}
DEFAULT_TIMES = ("07:00", "17:00")
DEFAULT_RUNS = 3
DEFAULT_EPISODES = 256
DEFAULT_OUT = "results/diagnose"  # a folder per driver below it
_BACK_CHUNK = 64  # frames scanned back at a time (each against every box up to the contact)
STOPPED_MPS = 0.1  # a car slower than this stands still
STALL_NEAR_M = 10.0  # a walker ahead within this distance of the car's centre is "there"
NOBODY = "nobody"


@dataclass(frozen=True)
class Geometry:
    """What the classifier needs besides the trajectories (Hz, seconds, m/s^2, metres)."""

    fps: int
    decision_s: float  # the driver's decision interval
    brake_mps2: float  # full-brake deceleration (VehicleParams.brake_max)
    length_m: float  # car body
    width_m: float
    radius_m: float  # walker radius (crowdsim.pedestrians.RADIUS_M)
    grid: ObsConfig  # the controller's grid


def geometry(vehicle: VehicleParams, fps: int, frames_per_decision: int,
             grid: ObsConfig) -> Geometry:
    """The :class:`Geometry` of a car, a frame rate, a decision interval (frames) and a grid."""
    return Geometry(fps=int(fps), decision_s=frames_per_decision / fps,
                    brake_mps2=float(vehicle.brake_max), length_m=float(vehicle.length_m),
                    width_m=float(vehicle.width_m), radius_m=float(ped_lib.RADIUS_M), grid=grid)


def to_local(points, origin, yaw) -> np.ndarray:
    """f64[..., 2]: world points f[..., 2] in the frame of a body at `origin` f[..., 2] with
    heading `yaw` f[...] (x forward, y left; :func:`crowdsim.geometry.to_local` in NumPy, with
    origin and yaw broadcast against the points)."""
    d = np.asarray(points, np.float64) - np.asarray(origin, np.float64)
    c, s = np.cos(np.asarray(yaw, np.float64)), np.sin(np.asarray(yaw, np.float64))
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def in_grid(local, grid: ObsConfig) -> np.ndarray:
    """bool[...]: car-frame points f[..., 2] (metres) that fall in a cell of `grid`
    (:func:`crowdsim.observation.cell_index`'s rule)."""
    local = np.asarray(local, np.float64)
    row = np.floor((grid.ahead_m - local[..., 0]) / grid.cell_m)
    col = np.floor((0.5 * grid.width_m - local[..., 1]) / grid.cell_m)
    return (row >= 0) & (row < grid.n_rows) & (col >= 0) & (col < grid.n_cols)


def _box_distance(local, half_length, half_width) -> np.ndarray:
    """f64[...]: distance from car-frame points to the body box (0 inside)."""
    dx = np.maximum(np.abs(local[..., 0]) - half_length, 0.0)
    dy = np.maximum(np.abs(local[..., 1]) - half_width, 0.0)
    return np.hypot(dx, dy)


def _in_swept_path(walker_xy, frames, car_xy, car_yaw, contact, geo: Geometry) -> np.ndarray:
    """bool[n]: whether the walker's centre at each of `frames` i64[n] (walker_xy f[n, 2])
    lies within the walker radius of a car box of some frame from that frame to `contact`."""
    first = int(frames.min())
    boxes = np.arange(first, contact + 1)
    local = to_local(walker_xy[:, None, :], car_xy[None, boxes], car_yaw[None, boxes])
    near = _box_distance(local, 0.5 * geo.length_m, 0.5 * geo.width_m) <= geo.radius_m
    return np.any(near & (boxes[None, :] >= frames[:, None]), axis=1)


def classify_contact(car_xy, car_yaw, car_speed, walker_xy, walker_active, contact: int,
                     geo: Geometry) -> dict:
    """Class of one contact at recorded frame `contact` (module docstring).

    car_xy f[F, 2], car_yaw f[F], car_speed f[F] (m/s): the car after each frame; walker_xy
    f[F, 2], walker_active bool[F]: the walker's. Returns {"class": "a" | "b" | "c",
    "t0_frame": the first frame of the stretch (None when the walker is not in the grid at
    contact), "lead_s", "stopping_s" (the stopping time at t0; None without t0),
    "speed_t0_mps"}.
    """
    car_xy, car_yaw = np.asarray(car_xy, np.float64), np.asarray(car_yaw, np.float64)
    walker_xy = np.asarray(walker_xy, np.float64)
    f = np.arange(contact + 1)
    seen = np.asarray(walker_active, bool)[f] & in_grid(
        to_local(walker_xy[f], car_xy[f], car_yaw[f]), geo.grid)
    if not seen[contact]:
        return {"class": OTHER, "t0_frame": None, "lead_s": 0.0, "stopping_s": None,
                "speed_t0_mps": None}
    t0, end = contact, contact  # frames end .. contact are in the stretch
    while end > 0:
        lo = max(0, end - _BACK_CHUNK)
        frames = np.arange(lo, end)
        ok = seen[lo:end] & _in_swept_path(walker_xy[frames], frames, car_xy, car_yaw,
                                           contact, geo)
        broken = np.flatnonzero(~ok)
        if len(broken):
            t0 = lo + int(broken[-1]) + 1
            break
        t0 = end = lo
    speed = float(np.asarray(car_speed)[t0])
    stopping = speed / geo.brake_mps2 + geo.decision_s
    lead = (contact - t0) / geo.fps
    cls = OTHER if t0 == contact else (AVOIDABLE if lead >= stopping else SPEED)
    return {"class": cls, "t0_frame": int(t0), "lead_s": lead, "stopping_s": stopping,
            "speed_t0_mps": speed}


def contact_events(touching, fps: int):
    """(frame i64[C], slot i64[C], time f64[C] s) of each walker that starts touching the car
    (``touching`` bool[F, P] after each frame; nobody touches before the first)."""
    from crowdsim.render import contact_events as events

    return events(touching, fps)


def classify_contacts(car_xy, car_yaw, car_speed, ped_xy, ped_active, touching, on_road,
                      geo: Geometry) -> list[dict]:
    """One record per contact of a recorded run or episode (F frames, P walker slots).

    car_xy f[F, 2], car_yaw f[F], car_speed f[F] m/s; ped_xy f[F, P, 2]; ped_active bool[F, P]
    (in the scene); touching bool[F, P] (touching the car after that frame); on_road bool[F, P]
    (on a carriageway). Returns per contact, in frame order: "slot", "contact_frame",
    "contact_t_s", "car_speed_mps" (at contact), "on_carriageway", "at" ("front": the walker's
    centre ahead of the front bumper, else "side"), and :func:`classify_contact`'s fields.
    """
    car_xy, car_yaw = np.asarray(car_xy, np.float64), np.asarray(car_yaw, np.float64)
    ped_xy, ped_active = np.asarray(ped_xy), np.asarray(ped_active, bool)
    frames, slots, times = contact_events(touching, geo.fps)
    out = []
    for fc, j, t in zip(frames, slots, times):
        fc, j = int(fc), int(j)
        local = to_local(ped_xy[fc, j], car_xy[fc], car_yaw[fc])
        rec = {"slot": j, "contact_frame": fc, "contact_t_s": float(t),
               "car_speed_mps": float(np.asarray(car_speed)[fc]),
               "on_carriageway": bool(np.asarray(on_road)[fc, j]),
               "at": "front" if local[0] > 0.5 * geo.length_m else "side"}
        rec |= classify_contact(car_xy, car_yaw, car_speed, ped_xy[:, j], ped_active[:, j],
                                fc, geo)
        out.append(rec)
    return out


# ----------------------------------------------------------------------------------- drivers


@dataclass(frozen=True)
class GuideDriver:
    """:func:`train.guide.guide_action` as a crowdsim driver (``DriverInput -> i32[]``),
    deciding every `frames_per_decision` frames (privileged: it reads the true state)."""

    vehicle: VehicleParams
    params: object  # train.guide.GuideParams
    frames_per_decision: int = 1

    def __call__(self, view: DriverInput) -> jax.Array:
        from train.guide import guide_action

        return guide_action(view.car, view.peds, view.route, self.vehicle, self.params)


@dataclass(frozen=True)
class CautiousDriver(GuideDriver):
    """The more cautious (lower-throttle) action of the rule driver and the creeping guide in
    every state (privileged), deciding every `frames_per_decision` frames: the teacher
    ``TrainConfig.teacher_in_town = "cautious"`` labels with (:mod:`train.teacher`)."""

    def __call__(self, view: DriverInput) -> jax.Array:
        from crowdsim.driver import RuleDriverParams, rule_based_action

        rule = rule_based_action(view, RuleDriverParams(), self.vehicle)
        return jnp.minimum(rule, super().__call__(view))


@dataclass(frozen=True, eq=False)
class WithLookahead:
    """The lower throttle of a privileged driver (`base`: a :class:`GuideDriver` or
    :class:`CautiousDriver`) and the look-ahead (`look`, a
    :class:`train.lookahead.LookaheadDriver`) in every state, in the town or in another world's
    scene (``in_world``), deciding every ``base.frames_per_decision`` frames: the teachers
    "guide_lookahead" and "cautious_lookahead" of :mod:`train.teacher`."""

    base: object
    look: object

    @property
    def frames_per_decision(self) -> int:
        return self.base.frames_per_decision

    def __call__(self, view: DriverInput) -> jax.Array:
        return self.in_world(self.look.roads, self.look.points, 0)(view)

    def in_world(self, roads, points, frame):
        """The driver (``DriverInput -> i32[]``) in the scene of `roads`, `points` at `frame`
        (:meth:`train.lookahead.LookaheadDriver.in_world`)."""
        look = self.look.in_world(roads, points, frame)
        return lambda view: jnp.minimum(self.base(view), look(view))


def make_driver(name: str, checkpoint=None, vehicle: VehicleParams | None = None,
                guide_fast: float | None = None, guide_yield_kerb: bool = False, town=None,
                clear_on_road_only: bool = False, clearance_m: float | None = None,
                reaction_frames: int = 0):
    """(driver, grid ObsConfig) for `name` in :data:`DRIVERS`: the driver, and the grid of the
    controller (at `checkpoint`, default the shipped one) that "in the grid" refers to.
    `guide_fast` m/s: the guide's cruise speed (default :class:`train.guide.GuideParams`'s);
    `guide_yield_kerb`: the guide's ``yield_kerb`` (no braking for kerb-waiting walkers);
    `town`: the town whose carriageways the look-ahead driver steps (default: the shipped
    one); `clear_on_road_only`: the look-ahead's clearance from walkers on the carriageway only
    (:func:`train.lookahead.plan_is_safe`); `clearance_m`: its clearance (default
    :data:`train.teacher.LOOKAHEAD_CLEARANCE_M`, the teachers'); `reaction_frames`: its plans
    hold each action at least this many frames (:class:`train.lookahead.LookaheadDriver`)."""
    from train.config import TrainConfig
    from train.controller import load_controller
    from train.driver import make_dqn_driver, resolve_checkpoint

    if name not in DRIVERS:
        raise ValueError(f"--driver: unknown driver {name!r}; expected one of {list(DRIVERS)}")
    vehicle = vehicle or VehicleParams()
    if name == "dqn":
        driver = make_dqn_driver(checkpoint)
        return driver, driver.obs_config
    ctrl = load_controller(resolve_checkpoint(checkpoint))
    if name == "rule":
        from crowdsim.driver import make_rule_based_driver

        return make_rule_based_driver(vehicle=vehicle), ctrl.grid_config
    look = None
    if name in LOOKING:
        import crowdsim
        from crowdsim.rollout import SimConfig, build_world
        from train.lookahead import LookaheadDriver
        from train.teacher import LOOKAHEAD_CLEARANCE_M

        config = SimConfig(vehicle=vehicle)
        world = build_world(town or crowdsim.load_town(), crowdsim.load_demand(), config)
        look = LookaheadDriver(world.roads, world.points, config,
                               frames_per_decision=ctrl.action_repeat,
                               clearance_m=(LOOKAHEAD_CLEARANCE_M if clearance_m is None
                                            else float(clearance_m)),
                               clear_on_road_only=clear_on_road_only,
                               reaction_frames=int(reaction_frames))
        if name == "lookahead":
            return look, ctrl.grid_config
    from train.dqn import guide_params

    g = guide_params(TrainConfig())  # the guide as the default recipe trains with it
    if guide_fast is not None:
        g = g.replace(fast=float(guide_fast))
    g = g.replace(yield_kerb=bool(guide_yield_kerb))
    kind = CautiousDriver if name in ("cautious", "cautious_lookahead") else GuideDriver
    base = kind(vehicle, g, frames_per_decision=ctrl.action_repeat)
    return (base if look is None else WithLookahead(base, look)), ctrl.grid_config


def frames_per_decision(driver) -> int:
    """Frames the driver holds each action (1 when it says nothing)."""
    return int(getattr(driver, "frames_per_decision", 1))


# ------------------------------------------------------------------------------------- town


def stall_profile(car_xy, car_yaw, car_speed, ped_xy, ped_active, ped_state, fps: int,
                  near_m: float = STALL_NEAR_M) -> dict:
    """What the car stood still for, over F recorded frames of one run.

    car_xy f32[F, 2] m, car_yaw f32[F] rad, car_speed f32[F] m/s; ped_xy f32[F, P, 2] m,
    ped_active bool[F, P], ped_state i8[F, P] (:func:`crowdsim.render.walker_states`); `fps`
    frames per second. Returns ``{"seconds", "stopped_s", "longest_stop_s", "nearest": {state
    name or NOBODY: stopped seconds}}``: a frame is stopped when the car is slower than
    ``STOPPED_MPS``; its walker is the nearest active one ahead of the car's centre (positive
    distance along its heading) within `near_m` of it.
    """
    from crowdsim.render import STATE_NAMES

    car_xy, ped_xy = np.asarray(car_xy, np.float64), np.asarray(ped_xy, np.float64)
    stopped = np.asarray(car_speed) < STOPPED_MPS
    rel = ped_xy - car_xy[:, None, :]
    heading = np.stack([np.cos(car_yaw), np.sin(car_yaw)], axis=-1)[:, None, :]
    ahead = np.sum(rel * heading, axis=-1) > 0.0
    dist = np.where(ahead & np.asarray(ped_active, bool), np.hypot(rel[..., 0], rel[..., 1]),
                    np.inf)
    dist = np.concatenate([dist, np.full((len(dist), 1), np.inf)], axis=-1)  # P may be 0
    state = np.concatenate([np.asarray(ped_state), np.zeros((len(dist), 1), np.int8)], axis=-1)
    nearest = np.argmin(dist, axis=-1)[:, None]
    there = np.take_along_axis(dist, nearest, -1)[:, 0] <= near_m
    state = np.take_along_axis(state, nearest, -1)[:, 0]
    label = np.where(there, state, len(STATE_NAMES))[stopped]  # NOBODY last
    counts = np.bincount(label, minlength=len(STATE_NAMES) + 1)
    names = list(STATE_NAMES) + [NOBODY]
    edges = np.diff(np.concatenate([[0], stopped.astype(np.int8), [0]]))
    longest = int(np.max(np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1), initial=0))
    return {"seconds": len(stopped) / fps, "stopped_s": int(stopped.sum()) / fps,
            "longest_stop_s": longest / fps,
            "nearest": {k: int(v) / fps for k, v in zip(names, counts)}}


def diagnose_town(key, town, grid, n_runs: int, driver, obs_config: ObsConfig, *, config=None,
                  progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Classify every collision of `n_runs` Monte Carlo runs of each traversal of `grid`.

    Returns {"runs": runs simulated, "collisions": the engine's count, "runs_with_collision",
    "replayed_collisions": contacts found in the replays (equal to the engine's), "records":
    one dict per collision ("world": "town", "traversal", "run", and
    :func:`classify_contacts`'s fields)}. `progress(stage, done, total)`: "runs" during the
    simulation, "replays" after each replay.
    """
    from crowdsim.render import ON_CARRIAGEWAY, record_run
    from crowdsim.rollout import SimConfig, run_key, simulate_traversals
    from crowdsim.rollout import frames_per_decision as engine_hold

    config = config or SimConfig()
    res = simulate_traversals(
        key, town, grid, n_runs, config=config, driver=driver,
        progress=None if progress is None else (lambda d, t: progress("runs", d, t)))
    geo = geometry(config.vehicle, config.fps, engine_hold(driver, config), obs_config)
    hits = np.argwhere(res.collisions > 0)
    records, replayed = [], 0
    for i, (t, r) in enumerate(hits):
        path, day, time = grid.label(int(t)).split()
        rec = record_run(run_key(key, int(t), int(r)), town, path, day, time, every=1,
                         config=config, driver=driver, obs_config=obs_config, grids=False)
        found = classify_contacts(rec["car_xy"], rec["car_yaw"], rec["car_speed"],
                                  rec["ped_xy"], rec["ped_active"], rec["touching"],
                                  rec["ped_state"] == ON_CARRIAGEWAY, geo)
        replayed += rec["collisions"]
        records += [{"world": "town", "traversal": grid.label(int(t)), "run": int(r), **c}
                    for c in found]
        if progress is not None:
            progress("replays", i + 1, len(hits))
    stalls = []
    timed_out = np.argwhere(res.stalled)
    for i, (t, r) in enumerate(timed_out):
        path, day, time = grid.label(int(t)).split()
        rec = record_run(run_key(key, int(t), int(r)), town, path, day, time, every=1,
                         config=config, driver=driver, obs_config=obs_config, grids=False)
        stalls.append({"traversal": grid.label(int(t)), "run": int(r),
                       **stall_profile(rec["car_xy"], rec["car_yaw"], rec["car_speed"],
                                       rec["ped_xy"], rec["ped_active"], rec["ped_state"],
                                       config.fps)})
        if progress is not None:
            progress("time-out replays", i + 1, len(timed_out))
    return {"runs": int(res.collisions.size), "collisions": int(res.collisions.sum()),
            "runs_with_collision": len(hits), "replayed_collisions": int(replayed),
            "time_outs": int(res.stalled.sum()), "mean_duration_s": float(res.duration_s.mean()),
            "decision_s": geo.decision_s, "records": records, "stalls": stalls}


def stall_table(stalls: list[dict], unit: str = "runs") -> str:
    """The time-outs' :func:`stall_profile` summed: one line of seconds and shares (`unit`:
    what a time-out is, "runs" or "episodes")."""
    if not stalls:
        return "time-outs: none"
    total = sum(x["seconds"] for x in stalls)
    stopped = sum(x["stopped_s"] for x in stalls)
    nearest = {k: sum(x["nearest"][k] for x in stalls) for k in stalls[0]["nearest"]}
    longest = np.median([x["longest_stop_s"] for x in stalls])
    shares = ", ".join(f"{k} {100 * v / stopped:.0f}%" for k, v in nearest.items()
                       if stopped > 0)
    return (f"time-outs: {len(stalls)} {unit}, the car stood still {stopped:.0f} s of their "
            f"{total:.0f} s ({100 * stopped / total:.0f}%), longest stop per run median "
            f"{longest:.1f} s; the nearest walker ahead within {STALL_NEAR_M:g} m while it "
            f"stood: {shares or '-'}")


# ---------------------------------------------------------------------------- intersections


@functools.lru_cache(maxsize=8)
def _episode_program(env, driver, n_decisions: int):
    """jit: (keys key[B], params) -> per-frame records of B episodes (leading axes B, frames)
    and per-episode (collision bool[B], contacts i32[B]): the driver decides every
    ``frames_per_decision`` frames; after its episode ends an env's state is held."""
    hold = frames_per_decision(driver)

    def one(key, params):
        k_reset, k_step = jax.random.split(key)
        _, state = env.reset(k_reset, params)

        def decision(carry, _):
            state, done, collision, contacts = carry
            act = (driver.in_world(params.scene.roads, params.scene.points, state.time)
                   if hasattr(driver, "in_world") else driver)  # the world's own scene
            action = act(DriverInput(car=state.car, route=params.route, peds=state.peds))

            def frame(c, _):
                state, done, collision, contacts = c
                _, new, _, terminated, info = env.step_env(k_step, state, action, params)
                new = jax.tree.map(lambda old, x: jnp.where(done, old, x), state, new)
                peds = new.peds
                record = {"car_xy": new.car.pos, "car_yaw": new.car.yaw,
                          "car_speed": new.car.speed, "ped_xy": peds.pos,
                          "ped_active": peds.active, "touching": new.touching & ~done,
                          "on_road": ped_lib.on_carriageway(
                              peds.pos, ped_lib.carriageways(peds, params.scene)),
                          "wait_s": peds.wait_s, "waiting": peds.waiting, "leg": peds.leg,
                          "arrived": new.car.arrived, "valid": ~done}
                collision = collision | (info["collision"] & ~done)
                contacts = contacts + jnp.where(done, 0, info["contacts"])
                done = done | terminated | info["truncated"]
                return (new, done, collision, contacts), record

            return jax.lax.scan(frame, (state, done, collision, contacts), None, length=hold)

        init = (state, jnp.asarray(False), jnp.asarray(False), jnp.int32(0))
        (_, _, collision, contacts), frames = jax.lax.scan(decision, init, None,
                                                           length=n_decisions)
        frames = jax.tree.map(lambda x: x.reshape((n_decisions * hold,) + x.shape[2:]), frames)
        return frames, collision, contacts

    return jax.jit(jax.vmap(one, in_axes=(0, None)))


def diagnose_intersection(key, scenario: str, n_episodes: int, driver, obs_config: ObsConfig,
                          *, chunk_size: int = 32,
                          progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Classify every collision of `n_episodes` episodes of `scenario` driven by `driver`, and
    profile what the car stood still for in those that time out.

    Episode i starts from ``fold_in(key, i)`` (:func:`crowdsim.evaluate.evaluate`'s episodes).
    Returns {"episodes", "collisions": episodes that ended in a collision, "contacts": walkers
    that started touching the car (the env's ``info["contacts"]``), "records": one dict per
    contact ("world": "intersection", "scenario", "episode", and :func:`classify_contacts`'s
    fields), "time_outs": episodes that reached the step limit without a collision or
    arriving, "stalls": one :func:`stall_profile` per time-out ("episode" added)}.
    `progress(scenario, done, total)` after each chunk of episodes.
    """
    import crowdsim
    from crowdsim.render import walker_states

    env, params = crowdsim.make(scenario)
    hold = frames_per_decision(driver)
    sim = params.sim
    geo = geometry(sim.vehicle, sim.fps, hold, obs_config)
    n_decisions = -(-int(params.max_steps_in_episode) // hold)
    program = _episode_program(env, driver, n_decisions)
    ep_keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(np.arange(n_episodes,
                                                                          dtype=np.uint32))
    n_collisions = n_contacts = 0
    records, stalls = [], []
    for lo in range(0, n_episodes, chunk_size):
        idx = np.arange(lo, min(lo + chunk_size, n_episodes))
        pick = np.concatenate([idx, np.full(chunk_size - len(idx), idx[0])])
        frames, collision, contacts = program(ep_keys[pick], params)
        collision = np.asarray(collision)[: len(idx)]
        n_collisions += int(collision.sum())
        n_contacts += int(np.asarray(contacts)[: len(idx)].sum())
        for b in np.flatnonzero(collision):
            ep = jax.device_get(jax.tree.map(lambda x, b=b: x[b], frames))
            n = int(ep["valid"].sum())
            found = classify_contacts(ep["car_xy"][:n], ep["car_yaw"][:n], ep["car_speed"][:n],
                                      ep["ped_xy"][:n], ep["ped_active"][:n],
                                      ep["touching"][:n], ep["on_road"][:n], geo)
            records += [{"world": "intersection", "scenario": scenario,
                         "episode": int(idx[b]), **c} for c in found]
        valid = np.asarray(frames["valid"])[: len(idx)]
        lengths = valid.sum(axis=1)
        arrived = np.asarray(frames["arrived"])[np.arange(len(idx)), np.maximum(lengths - 1, 0)]
        timed_out = ~collision & ~arrived & (lengths >= int(params.max_steps_in_episode))
        for b in np.flatnonzero(timed_out):
            ep = jax.device_get(jax.tree.map(lambda x, b=b: x[b], frames))
            n = int(lengths[b])
            state = walker_states(ep["on_road"][:n], ep["wait_s"][:n], ep["waiting"][:n],
                                  ep["leg"][:n], fps=sim.fps, timeout_s=sim.walkers.timeout_s)
            stalls.append({"episode": int(idx[b]),
                           **stall_profile(ep["car_xy"][:n], ep["car_yaw"][:n],
                                           ep["car_speed"][:n], ep["ped_xy"][:n],
                                           ep["ped_active"][:n], state, sim.fps)})
        if progress is not None:
            progress(scenario, int(idx[-1]) + 1, n_episodes)
    return {"episodes": int(n_episodes), "collisions": n_collisions, "contacts": n_contacts,
            "time_outs": len(stalls), "decision_s": geo.decision_s, "records": records,
            "stalls": stalls}


# ---------------------------------------------------------------------------------- summary


def summarize(records: list[dict]) -> dict:
    """Counts of a list of collision records: "n", per class "a" / "b" / "c", "on_carriageway",
    "off_carriageway", "front", "side", "mean_lead_s" (nan when none), "mean_speed_mps" (at
    contact)."""
    n = len(records)
    out = {"n": n}
    for c in (AVOIDABLE, SPEED, OTHER):
        out[c] = sum(r["class"] == c for r in records)
    out["on_carriageway"] = sum(r["on_carriageway"] for r in records)
    out["off_carriageway"] = n - out["on_carriageway"]
    out["front"] = sum(r["at"] == "front" for r in records)
    out["side"] = n - out["front"]
    out["mean_lead_s"] = float(np.mean([r["lead_s"] for r in records])) if n else math.nan
    out["mean_speed_mps"] = (float(np.mean([r["car_speed_mps"] for r in records])) if n
                             else math.nan)
    return out


def table(groups: dict[str, list[dict]], notes: dict[str, str] | None = None) -> str:
    """Text table of :func:`summarize` per group (e.g. "town", "intersection-3way")."""
    notes = notes or {}

    def share(k, n):
        return f"{k:d} ({100.0 * k / n:3.0f}%)" if n else f"{k:d}"

    head = (f"{'world':<19}{'coll.':>6}{'(a) avoidable':>15}{'(b) speed':>14}{'(c) other':>12}"
            f"{'on road':>14}{'off road':>12}{'front':>14}{'side':>12}{'lead s':>8}"
            f"{'v m/s':>7}")
    rows = [head]
    for name, recs in groups.items():
        s = summarize(recs)
        n = s["n"]
        lead = "-" if n == 0 else f"{s['mean_lead_s']:.2f}"
        speed = "-" if n == 0 else f"{s['mean_speed_mps']:.2f}"
        rows.append(f"{name:<19}{n:>6d}{share(s['a'], n):>15}{share(s['b'], n):>14}"
                    f"{share(s['c'], n):>12}{share(s['on_carriageway'], n):>14}"
                    f"{share(s['off_carriageway'], n):>12}{share(s['front'], n):>14}"
                    f"{share(s['side'], n):>12}{lead:>8}{speed:>7}")
        if name in notes:
            rows.append(f"{'':<19}{notes[name]}")
    return "\n".join(rows)


def _json_clean(x):
    if isinstance(x, dict):
        return {k: _json_clean(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_json_clean(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x


# ------------------------------------------------------------------------------ command line


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m train.diagnose", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--driver", default="dqn", help=f"one of {list(DRIVERS)} (default dqn)")
    ap.add_argument("--checkpoint", default=None,
                    help="controller.msgpack (or its folder): the dqn driver, and the grid of "
                         "every driver (default: the shipped controller)")
    ap.add_argument("--seed", type=int, default=VALIDATION_SEED,
                    help=f"root key of the runs and episodes (default {VALIDATION_SEED})")
    ap.add_argument("--runs", type=int, default=DEFAULT_RUNS, help="runs per traversal")
    ap.add_argument("--paths", nargs="+", default=None, help="town paths (default: all)")
    ap.add_argument("--days", nargs="+", default=None, help="days (default: all)")
    ap.add_argument("--times", nargs="+", default=list(DEFAULT_TIMES),
                    help="times of day (default 07:00 17:00)")
    ap.add_argument("--episodes", type=int, default=DEFAULT_EPISODES,
                    help="episodes per intersection scenario (0: none)")
    from train.guide import GuideParams

    ap.add_argument("--guide-fast", type=float, default=None,
                    help=f"the guide's cruise speed, m/s (default {GuideParams().fast:g})")
    ap.add_argument("--guide-yields-at-kerb", action="store_true",
                    help="the guide does not brake for walkers waiting at the kerb")
    ap.add_argument("--clear-on-road-only", action="store_true",
                    help="the look-ahead keeps its clearance from walkers on the carriageway "
                         "only (not from those waiting at the kerb)")
    ap.add_argument("--clearance", type=float, default=None,
                    help="the look-ahead's clearance from the walkers while the car moves, "
                         "metres (default: the teachers', train.teacher.LOOKAHEAD_CLEARANCE_M)")
    ap.add_argument("--reaction-frames", type=int, default=0,
                    help="the look-ahead's plans hold each action this many frames before "
                         "braking (default 0: its decision interval)")
    ap.add_argument("--out", default=None,
                    help=f"output folder (default {DEFAULT_OUT}/DRIVER)")
    return ap


def _check(args):
    """(town, grid, out folder) of the arguments; UsageError / ValueError naming the option."""
    from crowdsim.paths import UsageError, input_file, output_dir
    from crowdsim.rollout import traversal_grid
    from crowdsim.town import load_town

    if args.driver not in DRIVERS:
        raise UsageError(f"--driver: unknown driver {args.driver!r}; expected one of "
                         f"{list(DRIVERS)}")
    if args.runs < 1:
        raise UsageError(f"--runs: must be a positive integer (got {args.runs})")
    if args.episodes < 0:
        raise UsageError(f"--episodes: must be 0 or more (got {args.episodes})")
    if args.guide_yields_at_kerb and args.driver not in GUIDED:
        raise UsageError(f"--guide-yields-at-kerb: only for --driver {' or '.join(GUIDED)}")
    if args.clear_on_road_only and args.driver not in LOOKING:
        raise UsageError(f"--clear-on-road-only: only for --driver {' or '.join(LOOKING)} (got "
                         f"--driver {args.driver})")
    if args.clearance is not None and args.driver not in LOOKING:
        raise UsageError(f"--clearance: only for --driver {' or '.join(LOOKING)} (got --driver "
                         f"{args.driver})")
    if args.clearance is not None and not (math.isfinite(args.clearance)
                                           and args.clearance >= 0):
        raise UsageError(f"--clearance: must be a distance >= 0 m (got {args.clearance})")
    if args.reaction_frames and args.driver not in LOOKING:
        raise UsageError(f"--reaction-frames: only for --driver {' or '.join(LOOKING)} (got "
                         f"--driver {args.driver})")
    if args.reaction_frames < 0:
        raise UsageError(f"--reaction-frames: must be 0 or more (got {args.reaction_frames})")
    if args.guide_fast is not None and args.driver != "guide":
        raise UsageError(f"--guide-fast: only for --driver guide (got --driver {args.driver})")
    if args.guide_fast is not None and not (math.isfinite(args.guide_fast)
                                            and args.guide_fast > 0):
        raise UsageError(f"--guide-fast: must be a speed > 0 m/s (got {args.guide_fast})")
    if args.seed == 0:
        raise UsageError("--seed: 0 is the experiment's seed; diagnose on another")
    if args.checkpoint is not None:
        p = Path(args.checkpoint)
        input_file("--checkpoint", p / "controller.msgpack" if p.is_dir() else p)
    out = output_dir("--out", args.out or f"{DEFAULT_OUT}/{args.driver}")
    town = load_town()
    try:
        grid = traversal_grid(town, paths=args.paths, days=args.days, times=args.times)
    except ValueError as e:  # TownError / DemandError name the field: say the option
        msg = str(e)
        for field, opt in (("path:", "--paths:"), ("day:", "--days:"), ("time:", "--times:")):
            msg = msg.replace(field, opt, 1) if msg.startswith(field) else msg
        raise UsageError(msg) from None
    return town, grid, out


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from crowdsim.atomic import enable_compilation_cache, exit_on_sigterm, write_text
    from crowdsim.demand import DAYS, TIMES
    from crowdsim.paths import UsageError
    from crowdsim.rollout import use_all_cpu_cores

    exit_on_sigterm()
    use_all_cpu_cores()  # before JAX starts its backend: the town runs split over the cores
    enable_compilation_cache()
    try:
        town, grid, out = _check(args)
        driver, obs_config = make_driver(args.driver, args.checkpoint,
                                         guide_fast=args.guide_fast,
                                         guide_yield_kerb=args.guide_yields_at_kerb, town=town,
                                         clear_on_road_only=args.clear_on_road_only,
                                         clearance_m=args.clearance,
                                         reaction_frames=args.reaction_frames)
    except (UsageError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from tqdm import tqdm

    bars: dict[str, tqdm] = {}

    def progress(stage, done, total):
        if stage not in bars:
            bars[stage] = tqdm(total=total, desc=stage, unit="ep" if "-" in stage else "run",
                               leave=False)
        bars[stage].update(done - bars[stage].n)

    key = jax.random.key(args.seed)
    town_res = diagnose_town(key, town, grid, args.runs, driver, obs_config, progress=progress)
    inter = {s: diagnose_intersection(key, s, args.episodes, driver, obs_config,
                                      progress=progress)
             for s in SCENARIOS if args.episodes > 0}
    for bar in bars.values():
        bar.close()

    groups = {"town": town_res["records"]} | {s: r["records"] for s, r in inter.items()}
    notes = {"town": f"{town_res['runs']} runs ({len(grid)} traversals x {args.runs}), "
                     f"{town_res['collisions']} collisions (engine) in "
                     f"{town_res['runs_with_collision']} runs, "
                     f"{town_res['replayed_collisions']} in the replays; "
                     f"{town_res['time_outs']} time-outs, mean travel time "
                     f"{town_res['mean_duration_s']:.1f} s"}
    for s, r in inter.items():
        notes[s] = (f"{r['episodes']} episodes, {r['collisions']} with a collision, "
                    f"{r['contacts']} contacts (env)")
    hold, decision_s = frames_per_decision(driver), town_res["decision_s"]
    print(f"collisions of the {args.driver} driver, seed {args.seed}; stopping time = speed / "
          f"{VehicleParams().brake_max:g} m/s^2 + {decision_s:.3f} s (its decision interval, "
          f"{hold} frame(s))")
    print(table(groups, notes))
    print(f"town {stall_table(town_res['stalls'])}")
    for s, r in inter.items():
        print(f"{s} {stall_table(r['stalls'], unit='episodes')}")
    summary = {name: summarize(recs) for name, recs in groups.items()}
    doc = {
        "driver": args.driver, "checkpoint": args.checkpoint, "seed": args.seed,
        "guide_fast": args.guide_fast, "guide_yields_at_kerb": args.guide_yields_at_kerb,
        "clear_on_road_only": args.clear_on_road_only, "clearance_m": args.clearance,
        "reaction_frames": args.reaction_frames,
        "runs": args.runs, "paths": [grid.path_names[i] for i in np.unique(grid.path_idx)],
        "days": [DAYS[i] for i in np.unique(grid.day_idx)],
        "times": [TIMES[i] for i in np.unique(grid.time_idx)],
        "episodes": args.episodes, "decision_s": decision_s,
        "grid": asdict(obs_config), "classes": CLASS_NAMES,
        "town": {k: v for k, v in town_res.items() if k not in ("records", "stalls")},
        "time_outs": town_res["stalls"],
        "intersections": {s: {k: v for k, v in r.items() if k not in ("records", "stalls")}
                          for s, r in inter.items()},
        "intersection_time_outs": {s: r["stalls"] for s, r in inter.items()},
        "summary": summary,
        "collisions": town_res["records"] + [c for r in inter.values() for c in r["records"]],
    }
    path = Path(out) / "diagnosis.json"
    Path(out).mkdir(parents=True, exist_ok=True)
    write_text(path, json.dumps(_json_clean(doc), indent=1) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
