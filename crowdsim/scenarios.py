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

They do not yield to the car: they walk in front of it whatever its speed. They only never walk
into its body (:attr:`EnvParams.avoid_car`): once within ``avoid_margin_m`` of it they never step
closer, whichever side of the car they are on. Without that, a car that stops for them gets
walked into, and most of the rule-based driver's collisions would be with the car standing
still, which no driver can avoid; the paper's DDQN reached 100 % collision-free episodes. A rule
that only kept them out of a box around the car would not do either: one the car had stopped
beside would walk on into its side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from crowdsim import vehicle as veh_lib
from crowdsim.demand import Demand, day_index, load_demand, time_index
from crowdsim.observation import ObsConfig
from crowdsim.reward import RewardParams
from crowdsim.rollout import SimConfig, build_world
from crowdsim.town import Town, TownError, load_town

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


@dataclass(frozen=True, eq=False)
class Layout:
    """The drawable geometry of an intersection (NumPy, metres). Rectangles are (x0, x1, y0, y1)."""

    name: str
    area: tuple[float, float, float, float]  # the pedestrian area
    roads: tuple[tuple[float, float, float, float], ...]  # carriageways
    sidewalks: tuple[tuple[float, float, float, float], ...]
    crosswalks: tuple[tuple[float, float, float, float], ...]
    # (name, spawn points f64[Ks, 2], exit points f64[Ke, 2]): a pedestrian of an area appears
    # at one of its spawn points and walks to any of its Ks + Ke points; reaching an exit (on
    # the edge of the area) it leaves the scene.
    spawn_areas: tuple[tuple[str, np.ndarray, np.ndarray], ...]
    waypoints: np.ndarray  # f64[100, 2], the ego path from start to goal


@struct.dataclass
class EnvParams:
    """One scenario of the env. A pytree: params of the same scenario kind can be stacked, vmapped.

    Pedestrians live in P padded slots. ``spawn_mode`` says how a slot takes part in an episode:
    "uniform" (intersections): the slots with ``slot_arrival_step == 0`` come first; a number
    drawn uniformly from [n_initial_min, n_initial_max] of them is present from the start, every
    later slot appears at its arrival step; each slot joins a spawn group drawn by
    ``group_weight``. "demand" (town): slot i belongs to ``slot_group[i]`` and is present with
    probability ``slot_presence[i]``, from the start.
    """

    route: veh_lib.Route  # the ego path resampled every metre, padded to W points
    waypoints: jax.Array  # f32[100, 2] m: the 100 waypoints placed along the ego path
    points: jax.Array  # f32[G, K, 2] m: candidate spawn/destination points per group, padded
    n_points: jax.Array  # i32[G]: valid points of each group (destinations)
    # i32[G]: pedestrians appear at one of the first n_spawn_points points of their group; the
    # others are exits: a pedestrian that reaches one leaves the scene (town: no exits)
    n_spawn_points: jax.Array
    group_weight: jax.Array  # f32[G]: P(a slot joins group g) ("uniform" mode)
    slot_group: jax.Array  # i32[P]: group of each slot, -1 for padding ("demand" mode)
    slot_presence: jax.Array  # f32[P]: P(slot present in an episode) ("demand" mode)
    slot_arrival_step: jax.Array  # i32[P]: step at which a present slot appears (0: at reset)
    n_initial_min: jax.Array  # i32[]: fewest pedestrians present at reset ("uniform" mode)
    n_initial_max: jax.Array  # i32[]: most, inclusive ("uniform" mode)
    max_steps_in_episode: jax.Array  # i32[]: truncation after this many steps
    path_i: jax.Array  # i32[]: town path index (-1 for an intersection)
    day_i: jax.Array  # i32[]: day index into crowdsim.DAYS (-1 for an intersection)
    time_i: jax.Array  # i32[]: time index into crowdsim.TIMES (-1 for an intersection)
    reward: RewardParams = field(default_factory=RewardParams)
    scenario: str = struct.field(pytree_node=False, default="intersection-3way")
    spawn_mode: str = struct.field(pytree_node=False, default="uniform")
    # fps, vehicle geometry and limits, whether pedestrians yield to the car (and how).
    sim: SimConfig = struct.field(pytree_node=False, default_factory=SimConfig)
    obs: ObsConfig = struct.field(pytree_node=False, default_factory=ObsConfig)
    # Pedestrians never walk into the car (they do walk in front of it): one whose next move
    # would bring its edge within avoid_margin_m of the car body, and closer than it was,
    # stays where it is and turns to its next destination. The car can still drive into them.
    avoid_car: bool = struct.field(pytree_node=False, default=True)
    avoid_margin_m: float = struct.field(pytree_node=False, default=0.2)

    @property
    def dt(self) -> float:
        """Seconds per step."""
        return 1.0 / self.sim.fps

    @property
    def n_slots(self) -> int:
        """P, the padded number of pedestrian slots."""
        return int(self.slot_arrival_step.shape[-1])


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
        roads=((-h, h, -e, e), (-e, e, -h, -e)),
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
        roads=((-hx, hx, -e, e), (-e, e, -hy, hy)),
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
    return jnp.asarray(x, jnp.int32)


def intersection_params(
    layout: Layout,
    *,
    episode_s: float = EPISODE_S,
    initial_range: tuple[int, int] = INITIAL_RANGE,
    wave_size: int = WAVE_SIZE,
    wave_period_s: float = WAVE_PERIOD_S,
    avoid_car: bool = True,
    sim: SimConfig | None = None,
    reward: RewardParams | None = None,
    obs: ObsConfig | None = None,
) -> EnvParams:
    """EnvParams of an intersection layout (pedestrians do not yield to the car by default)."""
    sim = sim or SimConfig(pedestrians_yield=False)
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
    return EnvParams(
        route=_route(layout.waypoints, sim.vehicle),
        waypoints=jnp.asarray(layout.waypoints, jnp.float32),
        points=jnp.asarray(points),
        n_points=_i32([len(p) for p in groups]),
        n_spawn_points=_i32([len(sp) for _, sp, _ in layout.spawn_areas]),
        group_weight=jnp.full(n_groups, 1.0 / n_groups, jnp.float32),
        slot_group=jnp.full(n_slots, -1, jnp.int32),
        slot_presence=jnp.zeros(n_slots, jnp.float32),
        slot_arrival_step=_i32(arrival),
        n_initial_min=_i32(lo),
        n_initial_max=_i32(hi),
        max_steps_in_episode=_i32(max_steps),
        path_i=_i32(-1),
        day_i=_i32(-1),
        time_i=_i32(-1),
        reward=reward or RewardParams(),
        scenario=layout.name,
        spawn_mode="uniform",
        sim=sim,
        obs=obs or ObsConfig(),
        avoid_car=avoid_car,
    )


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

    Pedestrians are those of :func:`crowdsim.rollout.build_world` for the path (yielding to the
    car as in the Monte Carlo engine, unless `sim` says otherwise). The episode lasts
    ``sim.horizon_factor`` x the free-flow travel time of the path at the rule driver's cruise
    speed. All traversals of one town have the same shapes, so their params stack.
    """
    town = town or load_town()
    demand = demand or load_demand()
    sim = sim or SimConfig()
    if path not in town.path_names:
        raise TownError(f"path: unknown path {path!r}; this town has {list(town.path_names)}")
    p_i, d_i, t_i = town.path_names.index(path), day_index(day), time_index(time)
    world = build_world(town, demand, sim)
    route = jax.tree.map(lambda x: x[p_i], world.routes)
    slot_group = world.slot_group[p_i]
    presence = jnp.where(slot_group >= 0, world.presence[jnp.maximum(slot_group, 0), d_i, t_i], 0)
    length = town.path(path).length_m
    max_steps = int(math.ceil(sim.horizon_factor * length / sim.rule_driver.cruise_speed)) * sim.fps
    n_groups = world.points.shape[0]
    return EnvParams(
        route=route,
        waypoints=jnp.asarray(resample_n(town.path(path).waypoints, N_WAYPOINTS), jnp.float32),
        points=world.points,
        n_points=world.n_points,
        n_spawn_points=world.n_points,
        group_weight=jnp.full(n_groups, 1.0 / n_groups, jnp.float32),
        slot_group=slot_group,
        slot_presence=presence.astype(jnp.float32),
        slot_arrival_step=jnp.zeros(slot_group.shape, jnp.int32),
        n_initial_min=_i32(0),
        n_initial_max=_i32(0),
        max_steps_in_episode=_i32(max_steps),
        path_i=_i32(p_i),
        day_i=_i32(d_i),
        time_i=_i32(t_i),
        reward=reward or RewardParams(),
        scenario="town",
        spawn_mode="demand",
        sim=sim,
        obs=obs or ObsConfig(),
        avoid_car=False,  # they yield to the car as in the Monte Carlo engine (sim)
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
    """Stack params of one scenario kind (e.g. town traversals) along a new leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *params)
