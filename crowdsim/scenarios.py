"""The controller's worlds as environment parameters: two intersections and the town traversals.

Coordinates are metres, x east, y north, the intersection centre at the origin; traffic keeps
right, lanes are 3.5 m wide, sidewalks 2.5 m.

- ``intersection-3way`` (training): a T junction, the through road east-west and a stem from
  the south. The pedestrian area (sidewalks, crosswalks, carriageway) is 25 m x 25 m. The ego
  comes up the stem in its right lane (x = +1.75 m) from 50 m south, turns left (radius 5.25 m)
  and leaves west in its right lane (y = +1.75 m) to 50 m west: a 101 m path through 100
  waypoints.
- ``intersection-4way`` (unseen): a cross junction, 26 m x 17 m, with the same left turn but four
  corners, four crosswalks and a north arm.
- ``town``: one traversal (path, day, time) of the town of :mod:`crowdsim.town`, its
  pedestrians drawn from the demand profile as in :mod:`crowdsim.rollout`.

Pedestrians of an intersection belong to spawn areas (groups): each has spawn points on the
sidewalks at both ends of a crosswalk band (or, for the "diagonal" area, at every corner) and a
few exit points on the edge of the area. A pedestrian appears at a random spawn point of its
area and walks straight, at a constant speed drawn from 0.2-1.8 m/s, to random points of the same
area (spawn points or exits); about half of its legs cross the road, on the ego's path for the
south and west crossings, and the diagonal legs cut through the middle of the turn. Reaching an
exit it leaves the scene, so the crowd thins out unless renewed. At reset 5 to 30 of them
(uniform) are present; 5 more appear every 10 s (pre-allocated padded slots switched on at
their arrival step), so 50 slots cover the 45 s episode.

Pedestrians follow the walker model of :mod:`crowdsim.pedestrians`, the same in every
scenario and in the Monte Carlo engine: where a leg enters the carriageway (the layout's
``roads``, crosswalks included) they stop and check while the car is within 6 m, then walk on;
on the carriageway they do not yield; nobody walks into the car's body.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from crowdsim import vehicle as veh_lib
from crowdsim.arrays import device_array
from crowdsim.demand import Demand, day_index, load_demand, time_index
from crowdsim.observation import ObsConfig
from crowdsim.reward import RewardParams
from crowdsim.rollout import SimConfig, build_world, horizon_seconds
from crowdsim.town import Town, TownError, load_town
from crowdsim.world import (
    UNIFORM,
    Scene,
    TurnSweep,
    common_sizes,
    pad_scene,
    rectangle_road,
    roads_by_group,
    route_fillets,
)

SCENARIOS = ("intersection-3way", "intersection-4way", "town")
N_WAYPOINTS = 100
FPS = 15
EPISODE_S = 45.0
INITIAL_RANGE = (5, 30)  # pedestrians present at reset, uniform, inclusive
WAVE_SIZE = 5  # pedestrians that appear ...
WAVE_PERIOD_S = 10.0  # ... every this many seconds
LANE_M = 3.5
SIDEWALK_M = 2.5
APPROACH_M = 50.0  # ego start south of, and end west of, the intersection centre
# Each arm's carriageway reaches this far from the centre: past the ego's start and goal by a
# lane width (as a town road reaches past its end), so that the car is on it all the way.
ARM_M = APPROACH_M + LANE_M


@dataclass(frozen=True, eq=False)
class Layout:
    """The drawable geometry of an intersection (NumPy, metres). Rectangles are (x0, x1, y0, y1)."""

    name: str
    area: tuple[float, float, float, float]  # the pedestrian area
    # carriageways: the roads, whose arms reach ARM_M from the centre (layout_roads adds the
    # fillets of the ego's turn)
    roads: tuple[tuple[float, float, float, float], ...]
    sidewalks: tuple[tuple[float, float, float, float], ...]
    crosswalks: tuple[tuple[float, float, float, float], ...]
    # (name, spawn points f64[Ks, 2], exit points f64[Ke, 2]): a pedestrian of an area appears
    # at one of its spawn points and walks to any of its Ks + Ke points; reaching an exit (on
    # the edge of the area) it leaves the scene.
    spawn_areas: tuple[tuple[str, np.ndarray, np.ndarray], ...]
    waypoints: np.ndarray  # f64[100, 2], the ego path from start to goal


@struct.dataclass
class EnvParams:
    """One scenario of the env: its world (a :class:`crowdsim.world.Scene`) and the episode.

    A pytree of arrays, but for ``sim`` and ``obs`` (static: the frame rate, vehicle, walkers
    and grid are one for a whole batch): params of any scenarios stack with :func:`stack`
    (padded to common shapes) and vmap with ``in_axes=0``, so one batch can hold 3-way
    episodes, 4-way episodes and town traversals at once.
    """

    scene: Scene  # route, carriageways, spawn groups, crowd (see crowdsim.world)
    waypoints: jax.Array  # f32[100, 2] m: the 100 waypoints placed along the ego path
    max_steps_in_episode: jax.Array  # i32[]: truncation after this many steps
    path_i: jax.Array  # i32[]: town path index (-1 for an intersection)
    day_i: jax.Array  # i32[]: day index into crowdsim.DAYS (-1 for an intersection)
    time_i: jax.Array  # i32[]: time index into crowdsim.TIMES (-1 for an intersection)
    reward: RewardParams = field(default_factory=RewardParams)
    # fps, vehicle geometry and limits, the walkers' rules (pedestrians.WalkerParams).
    sim: SimConfig = struct.field(pytree_node=False, default_factory=SimConfig)
    obs: ObsConfig = struct.field(pytree_node=False, default_factory=ObsConfig)

    @property
    def route(self) -> veh_lib.Route:
        """The ego path (``scene.route``)."""
        return self.scene.route

    @property
    def dt(self) -> float:
        """Seconds per step."""
        return 1.0 / self.sim.fps

    @property
    def n_slots(self) -> int:
        """P, the padded number of pedestrian slots."""
        return self.scene.n_slots


def _strip(a, b, n: int) -> np.ndarray:
    """n points evenly from a to b (both included), f64[n, 2]."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1.0 - t) * np.asarray(a, float) + t * np.asarray(b, float)


def resample_n(points: np.ndarray, n: int) -> np.ndarray:
    """Exactly n points evenly spaced in arc length along a polyline f[N, 2]. f64[n, 2]."""
    p = np.asarray(points, dtype=np.float64)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    p, seg = p[keep], seg[seg > 1e-9]
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(s, cum, p[:, 0]), np.interp(s, cum, p[:, 1])], axis=1)


def left_turn_path(approach_m: float = APPROACH_M, n: int = N_WAYPOINTS) -> np.ndarray:
    """The ego's left turn: north up the right lane of the south arm, west along the west arm.

    Straight from (1.75, -approach) to (1.75, -3.5), a quarter circle about the corner
    (-3.5, -3.5) of radius 5.25 m, straight to (-approach, 1.75). f64[n, 2] metres.
    """
    half_lane, edge = 0.5 * LANE_M, LANE_M
    radius = edge + half_lane
    theta = np.linspace(0.0, 0.5 * np.pi, 91)
    arc = np.stack([-edge + radius * np.cos(theta), -edge + radius * np.sin(theta)], axis=1)
    dense = np.concatenate(
        [[[half_lane, -approach_m]], arc, [[-approach_m, half_lane]]], axis=0
    )
    return resample_n(dense, n)


def _ends(axis: str, a: float, b: float, n: int, offset: float) -> np.ndarray:
    """n points from a to b on each of the two sidewalks (at +-offset) of a road along `axis`,
    i.e. both ends of the crosswalks of that stretch. f64[2n, 2]."""
    t = np.linspace(a, b, n)
    sides = []
    for sign in (1.0, -1.0):
        o = np.full(n, sign * offset)
        sides.append(np.stack([t, o], 1) if axis == "x" else np.stack([o, t], 1))
    return np.concatenate(sides)


def layout_3way() -> Layout:
    """The T junction of the training scenario (25 m x 25 m)."""
    e, s, h = LANE_M, SIDEWALK_M, 12.5
    m = e + 0.5 * s  # sidewalk centre line, 4.75 m from the road centre
    areas = (
        # both ends of the south crosswalk band (the ego's approach lane); they leave south,
        # or west and east along the through road
        ("south crossing", _ends("y", -10.5, -4.5, 4, m),
         np.array([[m, -h], [-m, -h], [-h, -m], [h, -m]])),
        # both ends of the west crosswalk band (the ego's exit lane)
        ("west crossing", _ends("x", -10.5, -4.5, 4, m),
         np.array([[-h, m], [-h, -m], [-m, -h], [h, m]])),
        ("east crossing", _ends("x", 4.5, 10.5, 4, m),
         np.array([[h, m], [h, -m], [m, -h], [-h, m]])),
        # from every corner through the middle of the junction, across the ego's turn
        ("diagonal",
         np.array([[-5.5, -m], [-m, -5.5], [5.5, -m], [m, -5.5], [-3.0, m], [0.0, m], [3.0, m]]),
         np.array([[-h, m], [h, m], [-m, -h], [m, -h]])),
    )
    return Layout(
        name="intersection-3way",
        area=(-h, h, -h, h),
        roads=((-ARM_M, ARM_M, -e, e), (-e, e, -ARM_M, -e)),
        sidewalks=((-h, h, e, e + s), (-h, -e, -e - s, -e), (-e - s, -e, -h, -e),
                   (e, h, -e - s, -e), (e, e + s, -h, -e)),
        crosswalks=((-9.0, -6.0, -e, e), (6.0, 9.0, -e, e), (-e, e, -9.0, -6.0)),
        spawn_areas=areas,
        waypoints=left_turn_path(),
    )


def layout_4way() -> Layout:
    """The cross junction of the unseen test scenario (26 m x 17 m)."""
    e, s, hx, hy = LANE_M, SIDEWALK_M, 13.0, 8.5
    m = e + 0.5 * s
    areas = (
        ("south crossing", _ends("y", -7.5, -4.5, 3, m),  # the ego's approach lane
         np.array([[m, -hy], [-m, -hy], [-hx, -m], [hx, -m]])),
        ("north crossing", _ends("y", 4.5, 7.5, 3, m),
         np.array([[m, hy], [-m, hy], [-hx, m], [hx, m]])),
        ("west crossing", _ends("x", -11.0, -5.0, 4, m),  # the ego's exit lane
         np.array([[-hx, m], [-hx, -m], [-m, hy], [-m, -hy]])),
        ("east crossing", _ends("x", 5.0, 11.0, 4, m),
         np.array([[hx, m], [hx, -m], [m, hy], [m, -hy]])),
        ("diagonal",
         np.array([[sx * a, sy * b] for sx in (-1, 1) for sy in (-1, 1)
                   for a, b in ((5.5, m), (m, 5.5))]),
         np.array([[-m, hy], [m, -hy], [-hx, -m], [hx, m]])),
    )
    corners = tuple(
        r
        for sx in (-1, 1)
        for sy in (-1, 1)
        for r in (
            _rect(sx * e, sx * hx, sy * e, sy * (e + s)),
            _rect(sx * e, sx * (e + s), sy * e, sy * hy),
        )
    )
    return Layout(
        name="intersection-4way",
        area=(-hx, hx, -hy, hy),
        roads=((-ARM_M, ARM_M, -e, e), (-e, e, -ARM_M, ARM_M)),
        sidewalks=corners,
        crosswalks=((-9.5, -6.5, -e, e), (6.5, 9.5, -e, e), (-e, e, -7.5, -4.5),
                    (-e, e, 4.5, 7.5)),
        spawn_areas=areas,
        waypoints=left_turn_path(),
    )


def _rect(x0, x1, y0, y1):
    return (min(x0, x1), max(x0, x1), min(y0, y1), max(y0, y1))


def _route(waypoints: np.ndarray, vehicle: veh_lib.VehicleParams) -> veh_lib.Route:
    n = int(math.ceil(float(np.sum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))))) + 2
    return veh_lib.build_route(waypoints, n, vehicle)


def _i32(x) -> jax.Array:
    return device_array(x, np.int32)


# How far past the kerbs the car's body goes in the intersections' left turn (metres; see
# crowdsim.world.TurnSweep), measured as TOWN_TURN_SWEEP is: the turn is an arc, so the body
# only swings out, by up to 0.45 m, past the exit's kerb 7.5-25 m past the corner.
LAYOUT_TURN_SWEEP = TurnSweep(left_runout=((7.52, 25.01, 0.45),))


def layout_roads(layout: Layout) -> np.ndarray:
    """f32[R, 6]: the carriageways of an intersection layout: its road rectangles, then the
    fillets of the ego's turn (:func:`crowdsim.world.route_fillets` of
    :data:`LAYOUT_TURN_SWEEP`, plus 0.15 m): the strip along the exit's kerb, 0.60 m onto the
    north sidewalk of the west arm, short of its spawn points 1.25 m from the kerb."""
    rows = [rectangle_road(*r) for r in layout.roads]
    rows += list(route_fillets([layout.waypoints], LANE_M, LAYOUT_TURN_SWEEP))
    return np.stack(rows)


def intersection_params(
    layout: Layout,
    *,
    episode_s: float = EPISODE_S,
    initial_range: tuple[int, int] = INITIAL_RANGE,
    wave_size: int = WAVE_SIZE,
    wave_period_s: float = WAVE_PERIOD_S,
    sim: SimConfig | None = None,
    reward: RewardParams | None = None,
    obs: ObsConfig | None = None,
) -> EnvParams:
    """EnvParams of an intersection layout."""
    sim = sim or SimConfig()
    lo, hi = initial_range
    if not (isinstance(lo, int) and isinstance(hi, int) and 0 <= lo <= hi):
        raise ValueError(f"initial_range: must be integers 0 <= min <= max (got {initial_range!r})")
    if not episode_s > 0:
        raise ValueError(f"episode_s: must be positive (got {episode_s!r})")
    if not (isinstance(wave_size, int) and wave_size >= 0 and wave_period_s > 0):
        raise ValueError(
            f"wave_size/wave_period_s: need an integer >= 0 and a positive period "
            f"(got {wave_size!r}, {wave_period_s!r})"
        )
    max_steps = int(round(episode_s * sim.fps))
    wave_steps = int(round(wave_period_s * sim.fps))
    n_waves = (max_steps - 1) // wave_steps  # waves strictly inside the episode
    arrival = [0] * hi + [
        (k + 1) * wave_steps for k in range(n_waves) for _ in range(wave_size)
    ]
    groups = [np.concatenate([sp, de]) for _, sp, de in layout.spawn_areas]
    k_max = max(len(p) for p in groups)
    points = np.zeros((len(groups), k_max, 2), np.float32)
    for g, p in enumerate(groups):
        points[g, : len(p)] = p
    n_groups = len(layout.spawn_areas)
    n_slots = len(arrival)
    scene = Scene(
        route=_route(layout.waypoints, sim.vehicle),
        roads=device_array(roads_by_group(points, [len(p) for p in groups],
                                          layout_roads(layout))),
        points=device_array(points),
        n_points=_i32([len(p) for p in groups]),
        n_spawn_points=_i32([len(sp) for _, sp, _ in layout.spawn_areas]),
        spawn_mode=_i32(UNIFORM),
        group_weight=device_array(np.full(n_groups, 1.0 / n_groups, np.float32)),
        slot_group=device_array(np.full(n_slots, -1, np.int32)),
        slot_presence=device_array(np.zeros(n_slots, np.float32)),
        slot_arrival_step=_i32(arrival),
        n_initial_min=_i32(lo),
        n_initial_max=_i32(hi),
    )
    return EnvParams(
        scene=scene,
        waypoints=device_array(layout.waypoints, np.float32),
        max_steps_in_episode=_i32(max_steps),
        path_i=_i32(-1),
        day_i=_i32(-1),
        time_i=_i32(-1),
        reward=reward or RewardParams(),
        sim=sim,
        obs=obs or ObsConfig(),
    )


# A traversal's scene from its world, as one compiled program (op by op, each op compiles).
_scene_of = jax.jit(lambda world, p_i, d_i, t_i: world.scene(p_i, d_i, t_i))


def town_params(
    path: str = "A",
    day="Mon",
    time="09:00",
    *,
    town: Town | None = None,
    demand: Demand | None = None,
    sim: SimConfig | None = None,
    reward: RewardParams | None = None,
    obs: ObsConfig | None = None,
) -> EnvParams:
    """EnvParams of one town traversal (path, day, time).

    The scene is the Monte Carlo engine's (:meth:`crowdsim.rollout.World.scene`): for the same
    key, an episode is the engine's run. The episode lasts ``sim.horizon_factor`` x the
    free-flow travel time of the path at the rule driver's cruise speed, as the engine's
    horizon. All traversals of one town have the same shapes.
    """
    town = town or load_town()
    demand = demand or load_demand()
    sim = sim or SimConfig()
    if path not in town.path_names:
        raise TownError(f"path: unknown path {path!r}; this town has {list(town.path_names)}")
    p_i, d_i, t_i = town.path_names.index(path), day_index(day), time_index(time)
    world = build_world(town, demand, sim)
    return EnvParams(
        scene=_scene_of(world, p_i, d_i, t_i),
        waypoints=device_array(resample_n(town.path(path).waypoints, N_WAYPOINTS), np.float32),
        max_steps_in_episode=_i32(horizon_seconds(town, sim) * sim.fps),
        path_i=_i32(p_i),
        day_i=_i32(d_i),
        time_i=_i32(t_i),
        reward=reward or RewardParams(),
        sim=sim,
        obs=obs or ObsConfig(),
    )


LAYOUTS = {"intersection-3way": layout_3way, "intersection-4way": layout_4way}


def make_params(scenario: str = "intersection-3way", **kwargs) -> EnvParams:
    """EnvParams of a named scenario (one of :data:`SCENARIOS`); kwargs go to its builder."""
    if scenario in LAYOUTS:
        return intersection_params(LAYOUTS[scenario](), **kwargs)
    if scenario == "town":
        return town_params(**kwargs)
    raise ValueError(f"scenario: unknown scenario {scenario!r}; expected one of {list(SCENARIOS)}")


def stack(params: list[EnvParams]) -> EnvParams:
    """Params of any scenarios (one ``sim`` and ``obs``) padded to common shapes and stacked
    along a new leading axis: vmap the env over it with ``in_axes=0``."""
    sims = {(p.sim, p.obs) for p in params}
    if len(sims) != 1:
        raise ValueError(
            "params: stacked params must share sim and obs (static for the whole batch); "
            f"got {len(sims)} different (sim, obs) pairs"
        )
    sizes = common_sizes([p.scene for p in params])
    padded = [p.replace(scene=pad_scene(p.scene, **sizes)) for p in params]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *padded)
