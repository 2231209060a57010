"""A privileged driver that is collision-free by construction: it looks ahead in the true world.

At each decision it tries the actions from the most throttle down: an action is safe when,
holding it for the decision's frames and then braking fully, the car stops (and stands for the
rest of ``horizon_s``) without touching any walker, the walkers moving as the world moves them
(:func:`crowdsim.world.frame_step`, the very step of the engine and the env: walkers react to
where the car is, so the look-ahead is exact, not a prediction). It takes the fastest safe
action, and brakes when none is. Braking is the rest of the plan that made the last action
safe, so from a safe start every decision keeps a safe plan in hand (an induction, as the
emergency-stop checks of responsibility-sensitive safety): collisions can only come from a
start already too close, from walkers that enter the scene later (the look-ahead simulates the
walkers present), or from a stop longer than ``horizon_s``.

What it costs: the walkers nearest the car only (``slots``; walkers do not interact with each
other, so the others cannot touch the car within the horizon when these are all within reach),
for each of the three moving actions ``hold + horizon`` frames: about 100 frames of the nearest
walkers per decision. It is a yardstick of what the world allows (how fast a driver that never
hits anyone can be), and a teacher; it is not the controller, which sees its grid and speed.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from crowdsim import pedestrians as ped_lib
from crowdsim import world as world_lib
from crowdsim.driver import DriverInput, cruise_action

N_ACTIONS = 4  # 0 full brake ... 3 full throttle (crowdsim.vehicle.ACTION_THROTTLE)


@struct.dataclass
class _LookScene:
    """What the frame step reads of a scene: the car's route, the walkers' carriageways and
    destinations (:class:`crowdsim.world.Scene`'s fields of those names)."""

    route: object
    roads: jax.Array  # f32[G, R, 6]
    points: jax.Array  # f32[G, K, 2]


def nearest(peds: ped_lib.Pedestrians, car_pos, slots: int):
    """(the `slots` slots nearest `car_pos` f32[2], active walkers first, as a Pedestrians of
    `slots` slots (all of them when there are no more), the distance f32[] from the car's
    centre to the nearest active walker left out, inf when none is)."""
    d2 = jnp.where(peds.active, ped_lib.squared_norm(peds.pos - car_pos), jnp.inf)
    n = peds.pos.shape[0]
    if slots >= n:
        return peds, jnp.float32(jnp.inf)
    _, idx = jax.lax.top_k(-d2, slots + 1)
    kept = jax.tree.map(lambda x: x[idx[:slots]], peds)
    return kept, jnp.sqrt(d2[idx[slots]])


def reach_m(car_speed, horizon_s: float, hold_s: float, vehicle) -> jax.Array:
    """f32[]: how far from the car's centre a walker may stand now and still touch the car
    within the look-ahead: the car's travel (its speed after full throttle for `hold_s`, over
    the whole horizon), the walker's (its top speed over the horizon), the car's half diagonal,
    the walker's radius and a metre."""
    top = ped_lib.SPEED_RANGE_MPS[1]
    car_travel = (car_speed + vehicle.accel_max * hold_s) * horizon_s
    half_diag = 0.5 * (vehicle.length_m ** 2 + vehicle.width_m ** 2) ** 0.5
    return car_travel + top * horizon_s + half_diag + ped_lib.RADIUS_M + 1.0


def plan_is_safe(car, peds, action, scene, config, hold: int, frames: int, first_frame,
                 clearance_m: float = 0.0, clear_on_road_only: bool = False):
    """bool[]: holding `action` (i32[]) for `hold` frames, then full brake up to `frames`
    frames in all, keeps every walker of `peds` in `scene` more than `clearance_m` metres from
    the car body while the car moves (with `clear_on_road_only`, only the walkers whose disc
    touches a carriageway: one off it, waiting at the kerb or on the sidewalk, cannot be
    reached by the car body, which stays on the carriageway), and untouched once it stands
    (the frame step of the world, frame numbers from `first_frame`)."""
    def frame(c, i):
        car, peds, hit = c
        act = jnp.where(i < hold, action, 0)
        car, peds, gap = world_lib.frame_step(car, peds, first_frame + i, act, scene, config)
        kept_from = peds.on_road if clear_on_road_only else True
        keep = jnp.where((car.speed > 0.0) & kept_from, jnp.float32(clearance_m), 0.0)
        return (car, peds, hit | jnp.any(gap <= keep)), None

    (_, _, hit), _ = jax.lax.scan(frame, (car, peds, jnp.bool_(False)), jnp.arange(frames))
    return ~hit


def plan_hold(frames_per_decision: int, reaction_frames: int = 0) -> int:
    """Frames a plan holds its action before it brakes: the decision's frames, or
    `reaction_frames` when longer (plans that stay safe for a driver that replies late)."""
    return max(int(frames_per_decision), int(reaction_frames))


def lookahead_action(car, peds, route, roads, points, config, *, hold: int = 3,
                     horizon_s: float = 2.5, slots: int = 48, clearance_m: float = 0.0,
                     clear_on_road_only: bool = False, first_frame=0) -> jax.Array:
    """i32[]: the fastest action, at most the rule driver's on an empty road (its cruise
    speed and the turns' advisory speeds, :func:`crowdsim.driver.cruise_action`), whose plan
    (hold it `hold` frames, then brake) is safe for ``hold + horizon_s * fps`` frames among the
    `slots` walkers nearest the car, keeping `clearance_m` from them while it moves (from those
    on the carriageway only with `clear_on_road_only`; :func:`plan_is_safe`); 0 (full brake)
    when none is, or when a walker left out could be within reach (:func:`reach_m`).

    car, peds: the state (crowdsim Vehicle, Pedestrians); route: the car's Route; roads f32[G,
    R, 6] and points f32[G, K, 2]: the scene's carriageways and walker destinations; config: a
    :class:`crowdsim.rollout.SimConfig`; first_frame: the frame number now (when walkers
    appear)."""
    frames = hold + int(round(horizon_s * config.fps))
    near, left_out_m = nearest(peds, car.pos, slots)
    covered = left_out_m > reach_m(car.speed, horizon_s, hold / config.fps, config.vehicle)
    scene = _LookScene(route=route, roads=roads, points=points)
    moving = jnp.arange(1, N_ACTIONS)
    safe = jax.vmap(lambda a: plan_is_safe(car, near, a, scene, config, hold, frames,
                                           first_frame, clearance_m,
                                           clear_on_road_only))(moving)
    cap = cruise_action(car, route, config.rule_driver)
    best = jnp.max(jnp.where(safe & (moving <= cap), moving, 0))
    return jnp.where(covered, best, 0).astype(jnp.int32)


@dataclass(frozen=True, eq=False)
class LookaheadDriver:
    """:func:`lookahead_action` as a crowdsim driver (``DriverInput -> i32[]``) of the town's
    runs, deciding every `frames_per_decision` frames (its plans hold each action that long);
    `roads` and `points` are the town's (``crowdsim.rollout.World``'s: no walker appears
    during a town run, so the frame number plays no part), `config` the engine's SimConfig.
    Privileged: it reads the true state and steps the true world."""

    roads: jax.Array
    points: jax.Array
    config: object
    frames_per_decision: int = 3
    horizon_s: float = 2.5
    slots: int = 48
    clearance_m: float = 0.0
    clear_on_road_only: bool = False  # the clearance from walkers on the carriageway only
    reaction_frames: int = 0  # the plans hold each action at least this long (a late reply)

    def __call__(self, view: DriverInput) -> jax.Array:
        return self.in_world(self.roads, self.points, 0)(view)

    def in_world(self, roads, points, frame):
        """The driver (``DriverInput -> i32[]``) among the carriageways `roads` and walker
        destinations `points` of another world (an intersection's scene) at frame number
        `frame` (i32[]: the look-ahead lets the walkers due by then appear)."""
        def act(view: DriverInput) -> jax.Array:
            return lookahead_action(view.car, view.peds, view.route, roads, points,
                                    self.config,
                                    hold=plan_hold(self.frames_per_decision, self.reaction_frames),
                                    horizon_s=self.horizon_s, slots=self.slots,
                                    clearance_m=self.clearance_m,
                                    clear_on_road_only=self.clear_on_road_only,
                                    first_frame=frame)

        return act
