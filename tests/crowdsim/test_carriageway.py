"""The carriageway holds the car: wherever the car's body goes along a route, turns included,
the walkers' kerb test (:func:`crowdsim.pedestrians.on_carriageway`) says "carriageway", so a
walker standing where the car can drive always stops and checks before it steps there.

Pure pursuit (:mod:`crowdsim.vehicle`) leaves the lane in a turn by an amount that depends on
speed (its look-ahead is 2 + 0.6 v m, at least 3 m): it cuts a right turn's inner corner the
more the faster it goes, and swings out after a left turn, most at a creep. So the car is
driven, through the real vehicle step, along every route of every scenario under profiles that
cover the speeds it can have in a turn: each throttle action held all the way (a0, a1 never move
it; a2 and a3 reach the 15 m/s top speed), the rule driver with nobody about (4 m/s through
sharp turns), a steady cruise at 1 to 15 m/s (the corner speed ignored; 1 m/s stands for every
slower speed, whose look-ahead is the same 3 m) and random speed schedules (speeding up and
braking in the turn). At every frame the body's four corners and points every 0.25 m along its
edges must lie on the scenario's carriageway. The fillets that make it so
(:func:`crowdsim.world.turn_fillets`) must stay off the sidewalks' centre lines and spawn points.

The end of this file is the sizing run behind the fillets' sizes (``python -m
tests.crowdsim.test_carriageway``): the same drives at more speeds.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import crowdsim
from crowdsim import pedestrians as ped_lib
from crowdsim import vehicle as veh_lib
from crowdsim.driver import ACCELERATE_1, ACCELERATE_2, DECELERATE, DriverInput
from crowdsim.rollout import SimConfig, town_roads
from crowdsim.scenarios import LANE_M, LAYOUTS, layout_roads
from crowdsim.world import EMPTY_ROAD, segment_road

EDGE_STEP_M = 0.25  # spacing of the body points checked along its edges
HOLD, CRUISE, RULE = 0, 1, 2  # profile kinds
CREEP_MPS = 1.0  # the slowest steady speed driven


@dataclass(frozen=True)
class Profile:
    """How the car is driven: HOLD action `value` all the way; CRUISE at `value` m/s (the
    rule driver's speed band, actions a1-a3, turns not slowed for), or, with a `seed`, at a
    target speed drawn uniformly from [0, top speed] afresh every SWITCH_S seconds; or the RULE
    driver on an empty street."""

    name: str
    kind: int
    value: float = 0.0
    seed: int | None = None

    def targets(self, n_blocks: int, top_mps: float) -> np.ndarray:
        """f32[n_blocks]: the target speed of each SWITCH_S block (m/s)."""
        if self.seed is None:
            return np.full(n_blocks, self.value, np.float32)
        return np.random.default_rng(self.seed).uniform(0.0, top_mps, n_blocks).astype(np.float32)


SWITCH_S = 2.0  # a random profile changes its target speed this often
STEADY_MPS = (CREEP_MPS, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15)
PROFILES = (
    *(Profile(f"hold a{a}", HOLD, a) for a in range(len(veh_lib.ACTION_THROTTLE))),
    Profile("rule driver", RULE),
    *(Profile(f"cruise {v:g} m/s", CRUISE, v) for v in STEADY_MPS),
    *(Profile(f"random speeds #{k}", CRUISE, seed=k) for k in range(4)),
)


@dataclass(frozen=True)
class Scenario:
    """One route of one scenario: its waypoints f64[N, 2] (right-hand lane centres), its
    carriageway rows f32[R, 6] and lane width (metres)."""

    name: str
    waypoints: np.ndarray
    roads: np.ndarray
    lane_width: float


def scenarios() -> list[Scenario]:
    """Every route of every scenario: the town's paths, then the intersections' left turn."""
    town = crowdsim.load_town()
    out = [Scenario(f"town {p.name}", p.waypoints, town_roads(town), town.lane_width_m)
           for p in town.paths]
    for name, layout in LAYOUTS.items():
        lay = layout()
        out.append(Scenario(name, lay.waypoints, layout_roads(lay), LANE_M))
    return out


def _nobody() -> ped_lib.Pedestrians:
    """One pedestrian slot, not in the scene: what the rule driver sees on an empty street."""
    scene = SimpleNamespace(n_points=jnp.ones(1, jnp.int32), n_spawn_points=jnp.ones(1, jnp.int32),
                            roads=jnp.asarray(EMPTY_ROAD[None, None]))
    return ped_lib.walking([[1e4, 1e4]], [[1e4, 1e4]], 0.0, scene, active=[False])


def _action(kind, value, target, car: veh_lib.Vehicle, route: veh_lib.Route,
            config: SimConfig):
    """i32[]: the action of a profile (kind i32[], value f32[], target speed f32[] m/s now)
    for the car as it is."""
    v = car.speed
    cruise = jnp.where(v < target - 1.0, ACCELERATE_2, jnp.where(v < target, ACCELERATE_1,
                                                                  DECELERATE))
    rule = crowdsim.make_rule_based_driver(config.rule_driver, config.vehicle)(
        DriverInput(car=car, route=route, peds=_nobody()))
    hold = value.astype(jnp.int32)
    return jnp.select([kind == HOLD, kind == CRUISE], [hold, cruise], rule).astype(jnp.int32)


def _drive_one(route: veh_lib.Route, kind, value, targets, *, n_frames: int,
               config: SimConfig):
    """The car's poses f32[n_frames + 1, 3] (x, y m; yaw rad), from the start of `route` and
    after each frame of a driving profile (kind, value, targets f32[B] per SWITCH_S block),
    through the real vehicle step."""
    dt = 1.0 / config.fps
    block = int(round(SWITCH_S * config.fps))

    def frame(car, i):
        target = targets[jnp.minimum(i // block, targets.shape[0] - 1)]
        action = _action(kind, value, target, car, route, config)
        car = veh_lib.step(car, veh_lib.throttle_of(action), route, config.vehicle, dt)
        return car, jnp.concatenate([car.pos, car.yaw[None]])

    car = veh_lib.start_on(route)
    _, poses = jax.lax.scan(frame, car, jnp.arange(n_frames))
    return jnp.concatenate([jnp.concatenate([car.pos, car.yaw[None]])[None], poses])


@functools.partial(jax.jit, static_argnames=("n_frames", "config"))
def _drive_all(routes, kinds, values, targets, *, n_frames, config):
    """f32[S, Q, n_frames + 1, 3]: the poses of every route (stacked, S) under every profile
    (kinds i32[Q], values f32[Q], targets f32[Q, B])."""
    one = functools.partial(_drive_one, n_frames=n_frames, config=config)
    over_profiles = jax.vmap(one, in_axes=(None, 0, 0, 0))
    return jax.vmap(over_profiles, in_axes=(0, None, None, None))(routes, kinds, values, targets)


def body_outline(vehicle: veh_lib.VehicleParams, step_m: float = EDGE_STEP_M) -> np.ndarray:
    """f64[M, 2]: points of the car body's outline in its own frame (x forward, y left,
    metres): the four corners and points at most `step_m` apart along each edge."""
    hl, hw = 0.5 * vehicle.length_m, 0.5 * vehicle.width_m
    corners = np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]])
    points = []
    for a, b in zip(corners, np.roll(corners, -1, axis=0)):
        n = int(math.ceil(np.linalg.norm(b - a) / step_m))
        points.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
    return np.concatenate(points)


def body_points(poses: np.ndarray, outline: np.ndarray) -> np.ndarray:
    """f64[F, M, 2]: the outline points f[M, 2] of the body at each pose f[F, 3] (x, y, yaw)."""
    c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
    x = poses[:, None, 0] + c * outline[None, :, 0] - s * outline[None, :, 1]
    y = poses[:, None, 1] + s * outline[None, :, 0] + c * outline[None, :, 1]
    return np.stack([x, y], axis=-1)


_on_carriageway = jax.jit(ped_lib.on_carriageway, static_argnums=2)


def on_carriageway(points: np.ndarray, roads: np.ndarray, radius: float = 0.0,
                   chunk: int = 1 << 16) -> np.ndarray:
    """bool[N]: the walkers' own kerb test of points f[N, 2] (discs of `radius` metres)
    against rows f32[R, 6], in chunks of one shape (one compiled program)."""
    pts = np.asarray(points, np.float32)
    out = []
    for i in range(0, len(pts), chunk):
        part = pts[i: i + chunk]
        padded = np.concatenate([part, np.zeros((chunk - len(part), 2), np.float32)])
        out.append(np.asarray(jax.device_get(_on_carriageway(padded, roads, radius)))
                   [: len(part)])
    return np.concatenate(out) if out else np.zeros(0, bool)


def distance_off(points: np.ndarray, roads: np.ndarray) -> np.ndarray:
    """f64[N]: metres from each point f[N, 2] to the nearest carriageway row f[R, 6] (0 on one)."""
    d = points[:, None, :] - roads[None, :, 0:2]
    along = d[..., 0] * roads[:, 2] + d[..., 1] * roads[:, 3]
    across = d[..., 1] * roads[:, 2] - d[..., 0] * roads[:, 3]
    da = np.maximum(np.abs(along) - roads[:, 4], 0.0)
    dc = np.maximum(np.abs(across) - roads[:, 5], 0.0)
    return np.min(np.hypot(da, dc), axis=1)


@dataclass(frozen=True)
class OffRoad:
    """How a drive left the carriageway: frames with some body point off it, of all frames
    driven, the largest distance off (metres) and the worst point (x, y)."""

    frames_off: int
    frames: int
    max_off_m: float
    worst: tuple[float, float] | None

    def __str__(self):
        where = "" if self.worst is None else f" near ({self.worst[0]:.2f}, {self.worst[1]:.2f})"
        return f"{self.frames_off}/{self.frames} frames off, by up to {self.max_off_m:.2f} m{where}"


def moving_part(poses: np.ndarray) -> np.ndarray:
    """The poses f[F, 3] of a drive up to its last move (standing frames carry no new pose)."""
    moved = np.flatnonzero(np.any(np.diff(poses, axis=0) != 0.0, axis=1))
    return poses[: (moved[-1] + 2) if len(moved) else 1]


def off_road(poses: np.ndarray, roads: np.ndarray, vehicle: veh_lib.VehicleParams) -> OffRoad:
    """The :class:`OffRoad` of a drive's poses f[F, 3] on carriageway rows f32[R, 6]."""
    pts = body_points(poses, body_outline(vehicle))
    on = on_carriageway(pts.reshape(-1, 2), roads).reshape(pts.shape[:2])
    bad = ~on.all(axis=1)
    if not bad.any():
        return OffRoad(0, len(poses), 0.0, None)
    off_pts = pts[~on]
    dist = distance_off(off_pts, np.asarray(roads, np.float64))
    return OffRoad(int(bad.sum()), len(poses), float(dist.max()), tuple(off_pts[dist.argmax()]))


def drive_scenarios(config: SimConfig | None = None, profiles=PROFILES):
    """{scenario name: (Scenario, {profile name: poses f32[F, 3]})} for every route of every
    scenario under every profile, each drive cut after its last move."""
    config = config or SimConfig()
    scens = scenarios()
    length = max(float(np.sum(np.linalg.norm(np.diff(s.waypoints, axis=0), axis=1)))
                 for s in scens)
    n_route = int(math.ceil(length / veh_lib.ROUTE_SPACING_M)) + 2
    routes = [veh_lib.build_route(s.waypoints, n_route, config.vehicle) for s in scens]
    stacked = jax.tree.map(lambda *xs: np.stack(xs), *routes)
    n_frames = int(math.ceil(length / (0.8 * CREEP_MPS) * config.fps))
    n_blocks = int(math.ceil(n_frames / (SWITCH_S * config.fps)))
    targets = np.stack([p.targets(n_blocks, config.vehicle.max_speed) for p in profiles])
    poses = jax.device_get(_drive_all(
        stacked, np.array([p.kind for p in profiles], np.int32),
        np.array([p.value for p in profiles], np.float32), targets, n_frames=n_frames,
        config=config))
    return {s.name: (s, {p.name: moving_part(np.asarray(poses[i, j], np.float64))
                         for j, p in enumerate(profiles)})
            for i, s in enumerate(scens)}


@pytest.fixture(scope="module")
def drives():
    return drive_scenarios()


SCENARIO_NAMES = tuple(s.name for s in scenarios())


@pytest.mark.parametrize("scenario", SCENARIO_NAMES)
def test_every_drive_reaches_the_end_of_its_route(drives, scenario):
    """The drives cover whole routes (the check below sees every turn): a moving profile
    reaches the last route point; a0 and a1 from a standstill never move."""
    scen, by_profile = drives[scenario]
    end = scen.waypoints[-1]
    for p in PROFILES:
        poses = by_profile[p.name]
        if p.kind == HOLD and veh_lib.ACTION_THROTTLE[int(p.value)] <= 0.0:
            assert len(poses) == 1, p.name
        else:
            assert np.linalg.norm(poses[-1, :2] - end) < 1.5, (p.name, poses[-1])


@pytest.mark.parametrize("scenario", SCENARIO_NAMES)
def test_the_car_body_stays_on_the_carriageway(drives, scenario):
    """At every frame of every drive, the body's corners and points every 0.25 m along its
    edges are on the carriageway, as the walkers' kerb test sees it."""
    scen, by_profile = drives[scenario]
    vehicle = SimConfig().vehicle
    report = {name: off_road(poses, scen.roads, vehicle) for name, poses in by_profile.items()}
    bad = {name: str(r) for name, r in report.items() if r.frames_off}
    assert not bad, f"{scenario}: the car body leaves the carriageway: {bad}"


def _on(roads, *points) -> list[bool]:
    return [bool(x) for x in on_carriageway(np.array(points, np.float64), roads)]


def test_fillets_cover_the_turn_corners_but_not_the_sidewalks_beyond():
    """Where the car's body goes in a turn is carriageway; the sidewalk centre line beside it
    is not (town sidewalks: 4.5-6.5 m from the road centre; intersections: 3.5-6 m)."""
    town = town_roads(crowdsim.load_town())
    # path A turns right at (1.75, 98.25): the inner kerb corner is (3.5, 96.5)
    assert _on(town, (3.8, 96.2), (3.5 + 4.0, 96.5 - 0.5), (3.5 - 0.5, 96.5 - 4.0)) == [True] * 3
    # the sidewalk centre line, at the corner (a mall has a spawn point there) and away from it
    assert _on(town, (5.5, 94.5), (5.5, 80.0), (20.0, 94.5)) == [False] * 3
    # path A turns left at (221.75, 98.25) and swings out past x = 223.5 heading north
    assert _on(town, (224.5, 101.5), (224.2, 118.25)) == [True] * 2
    assert _on(town, (225.5, 104.5), (225.5, 118.25), (225.5, 140.0)) == [False] * 3
    for name, layout in LAYOUTS.items():  # the left turn swings out past y = 3.5 heading west
        roads = layout_roads(layout())
        assert _on(roads, (-12.0, 3.9), (-20.0, 3.9)) == [True] * 2, name
        assert _on(roads, (-12.0, 4.75), (-4.5, 3.6), (-30.0, 3.6)) == [False] * 3, name


def _town_sidewalk_centre_lines(town, step_m: float = 0.25) -> np.ndarray:
    """f64[N, 2]: points every `step_m` along both sidewalk centre lines of every town road,
    5.5 m from its centre line, away from the junctions: at least 6.5 m (beyond the other
    sidewalk) from every other road's centre line."""
    pts = []
    for i, (a, b) in enumerate(town.roads):
        u = (b - a) / np.linalg.norm(b - a)
        t = np.arange(0.0, np.linalg.norm(b - a) + 1e-9, step_m)[:, None]
        line = np.concatenate([a + t * u + side * 5.5 * np.array([-u[1], u[0]])
                               for side in (1.0, -1.0)])
        others = np.stack([segment_road(c, d, 6.5 - 1e-3)
                           for j, (c, d) in enumerate(town.roads) if j != i])
        pts.append(line[~on_carriageway(line, others)])
    return np.concatenate(pts)


def _layout_sidewalk_centre_lines(lay, step_m: float = 0.25) -> np.ndarray:
    """f64[N, 2]: points every `step_m` along the long centre line of each sidewalk, inside
    it (its ends touch the kerbs)."""
    pts = []
    for x0, x1, y0, y1 in lay.sidewalks:
        if x1 - x0 >= y1 - y0:
            x = np.arange(x0 + 0.5 * step_m, x1, step_m)
            pts.append(np.stack([x, np.full_like(x, 0.5 * (y0 + y1))], axis=1))
        else:
            y = np.arange(y0 + 0.5 * step_m, y1, step_m)
            pts.append(np.stack([np.full_like(y, 0.5 * (x0 + x1)), y], axis=1))
    return np.concatenate(pts)


def test_walkers_start_on_sidewalks_and_the_fillets_keep_off_their_centre_lines():
    """No walker standing at a spawn or exit point of any scenario, or on a sidewalk centre line
    away from the junctions, touches the carriageway (the town's right-turn cuts do cross the
    centre lines within the corner square where two sidewalks meet, where the car goes at
    speed)."""
    town = crowdsim.load_town()
    roads = town_roads(town)
    spawn = np.concatenate([lm.spawn_points for lm in town.landmarks])
    body = ped_lib.RADIUS_M  # a walker's whole body, not only its centre, is off the road
    assert not on_carriageway(spawn, roads, body).any()
    assert not on_carriageway(_town_sidewalk_centre_lines(town), roads, body).any()
    for name, layout in LAYOUTS.items():
        lay = layout()
        roads = layout_roads(lay)
        points = np.concatenate([np.concatenate([sp, ex]) for _, sp, ex in lay.spawn_areas])
        assert not on_carriageway(points, roads, body).any(), name
        # (these lines run to the kerbs at their ends: their centres only)
        assert not on_carriageway(_layout_sidewalk_centre_lines(lay), roads).any(), name


# The sizing run behind crowdsim.rollout.TOWN_TURN_SWEEP and crowdsim.scenarios.LAYOUT_TURN_SWEEP:
# python -m tests.crowdsim.test_carriageway prints the sweep of every scenario family.

SIZING_PROFILES = (
    *PROFILES[:5],  # each action held, the rule driver
    *(Profile(f"cruise {v:g} m/s", CRUISE, float(v)) for v in np.arange(0.25, 15.01, 0.25)),
    *(Profile(f"random speeds #{k}", CRUISE, seed=k) for k in range(32)),
)


def _right_turn_frame(points, turn, half_lane):
    """f64[2N]: (x, y) metres past the exit and the entry road's inner kerb of a right-angle
    right turn, for points f[N, 2] past both, symmetrised (both kerbs alike)."""
    a, b = turn.entry, turn.exit
    rel = points - (turn.corner + half_lane * (b - a))
    x, y = rel @ -a, rel @ b
    past = (x > 0.0) & (y > 0.0)
    return np.concatenate([x[past], y[past]]), np.concatenate([y[past], x[past]])


def _left_turn_frame(points, turn, half_lane):
    """f64[N] along the exit from the turn's corner, f64[N] past the exit's outer kerb (metres),
    for points f[N, 2] past that kerb."""
    b = turn.exit
    rel = points - turn.corner
    s, d = rel @ b, rel @ np.array([b[1], -b[0]]) - half_lane
    return s[d > 0.0], d[d > 0.0]


def measure_turn_sweeps(kerb_out_m: float = 0.8, runout_steps=(0.75,), radius_m: float = 40.0):
    """{family: the sweep's figures (metres, no margin)} of the SIZING_PROFILES drives, per
    scenario family ("town", "intersection"): right turns, for a kerb strip `kerb_out_m` wide,
    the cut's depth along the bisector and the strip's length; left turns, the run-out as a
    staircase (from, to, out) of the widths `runout_steps` (town) or one strip."""
    from crowdsim.world import route_turns  # the fillet code under test

    drives = drive_scenarios(profiles=SIZING_PROFILES)
    outline = body_outline(SimConfig().vehicle)
    found = {}
    for scen, by_profile in drives.values():
        family = scen.name.split()[0].split("-")[0]
        pts = np.concatenate([body_points(p, outline).reshape(-1, 2) for p in by_profile.values()])
        half_lane = 0.5 * scen.lane_width
        for turn in route_turns(scen.waypoints, scen.lane_width):
            near = pts[np.linalg.norm(pts - turn.corner, axis=1) < radius_m]
            frame = _right_turn_frame if turn.right else _left_turn_frame
            parts = found.setdefault((family, turn.right), [[], []])
            for part, values in zip(parts, frame(near, turn, half_lane)):
                part.append(values)
    out = {}
    for (family, right), (u, v) in found.items():
        u, v = np.concatenate(u), np.concatenate(v)
        fig = out.setdefault(family, {})
        if right:
            mid = (u > kerb_out_m) & (v > kerb_out_m)
            fig["right_cut_m"] = float(np.max((u + v)[mid]) / math.sqrt(2.0))
            fig["right_kerb_along_m"] = float(np.max(v[u <= kerb_out_m]))
        elif len(u):
            steps = runout_steps if family == "town" else ()
            widths, lows = (float(v.max()), *steps), (*steps, 0.0)
            fig["left_runout"] = [(float(u.min()), float(u[v > lo].max()), w)
                                  for w, lo in zip(widths, lows)]
    return out


if __name__ == "__main__":
    for family, figures in measure_turn_sweeps().items():
        print(family, figures)
