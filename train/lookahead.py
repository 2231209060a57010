"""A look-ahead guide: the fastest action after which braking still keeps clear (privileged).

The intersection env is deterministic given its state (pedestrians' destinations come from a
hash, their speeds are fixed, they never walk into the car), so a driver that reads the true
state can play the future. For each of the four actions this guide plays it for ``commit``
decisions (``commit x action_repeat`` frames of the env's own ``_transition``), then brakes
fully until the car stands, and keeps the actions whose roll-outs are clear; it takes the
highest such throttle allowed by its cruise speed (``fast``, capped by the route's advisory
speed and, with ``creep`` > 0, by ``creep`` while anybody not behind the car is within
``near_m`` of its centre), and if none is clear the action whose exact roll-out keeps furthest
from contact.

"Clear" depends on ``model``:

- ``"both"`` (default): no contact in the exact roll-out, and in a naive roll-out in which
  pedestrians walk on as if the car were not there (walkers that neither stop at the kerb nor
  keep clear of the car) the car, while faster than ``margin_above_mps``, keeps
  ``margin_m + margin_s x speed`` metres from everybody ahead of its centre (frames with the
  car standing do not count there).
- ``"exact"``: the exact roll-out only, keeping that clearance in it.

The speed term ``margin_s x speed`` applies to pedestrians within ``corridor_m`` of the car's
sides (default inf: everybody); those further out keep ``margin_m`` only.

Where it is used:

- as the teacher of a training run (``TrainConfig.guide_kind = "lookahead"``, its ``guide_*``
  fields): exploratory actions are the guide's with probability ``guide_prob``, and with
  ``imitation_weight`` > 0 its action on every stored state is the label of the large-margin
  imitation loss (:func:`train.dqn.margin_loss`). It reads the true state; the learner reads
  only its grid and speed. ``python -m train.teacher`` scores a teacher driving alone;
- as the shield of a controller (:mod:`train.shield`): the same roll-outs on a world rebuilt
  from the controller's own grid.

The shipped controller (``train/data/controller.json``) is a Double DQN trained with imitation
of this guide (``"both"``, 0.1 m + 0.4 s x speed within 0.3 m of the car's sides, at every
speed, ``creep = 4``: its ``guide_*`` config) and trained behind a shield; it acts by the
fastest action within ``q_tolerance`` = 0.8 of the best Q-value, behind a shield with
``model = "exact"`` keeping 0.1 m + 0.1 s x speed at every speed with ``creep = 4`` (its
``"shield"`` entry).

Why a look-ahead: the creeping guide of :mod:`train.guide` reads only where pedestrians are and
where they will be ``predict_s`` later, so it brakes for gaps that stay open and a learner
that imitates it cannot drive better than it does. As a teacher, settings that keep a
clearance at every speed (``margin_above_mps = 0``) and creep near pedestrians (``creep``
> 0) are easier for a grid-only learner to follow than ones that pass walking pedestrians
with centimetres to spare at low speed or count on the walkers keeping clear of the car
(``"exact"``, which drives through gaps that close as the car passes); the defaults here are
not those of the shipped teacher. The settings compared, with their figures, are in
docs/experiments.md.

With ``commit = 2`` a chosen action is clear even when the brake comes one decision late, the
learner's typical error. Since a standing car is never walked into and the exact roll-out of
the chosen action ends standing, the next decision's full brake is clear too, so the guide
driving alone never collides (tests/train/test_lookahead.py).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from crowdsim import pedestrians as ped_lib
from crowdsim.geometry import to_local
from train.guide import anyone_near, cruise_action

N_ACTIONS = 4
FULL_BRAKE = 0


@struct.dataclass
class LookaheadParams:
    """How far and how cautiously the guide looks ahead (decisions, m/s, metres, seconds)."""

    commit: int = struct.field(pytree_node=False, default=2)  # decisions before the brake
    action_repeat: int = struct.field(pytree_node=False, default=3)  # frames per decision
    fast: float = 8.5  # cruise speed while clear (m/s), capped by the route's advisory speed
    margin_m: float = 0.5  # clearance kept ahead of the car's centre while it moves ...
    margin_s: float = 0.3  # ... plus this many seconds of its speed ...
    margin_above_mps: float = 2.0  # ... once it is faster than this (slower: contact only)
    # The speed term applies to pedestrians within this many metres of the car's sides (in
    # its frame, ahead of its centre); those further out keep margin_m only. inf: everybody.
    corridor_m: float = math.inf
    # > 0: cruise no faster than this (m/s) while anybody not behind the car is within
    # near_m of its centre, as the creeping guide does (train.guide.anyone_near); 0: no cap.
    creep: float = 0.0
    near_m: float = 6.0
    # "exact": the env's own roll-out (pedestrians never walk into the car), clearance kept
    # as above; "both": clear of contact in the exact roll-out and, with the clearance, in a
    # naive one in which pedestrians walk on as if the car were not there (walkers that
    # neither stop at the kerb nor keep clear of the car; only frames in which the car moves
    # count).
    model: str = struct.field(pytree_node=False, default="both")


def horizon_frames(lp: LookaheadParams, vehicle, fps: int) -> int:
    """Frames played per candidate: the committed ones and a full stop from top speed."""
    stop = math.ceil(vehicle.max_speed / vehicle.brake_max * fps) + 2
    return lp.commit * lp.action_repeat + stop


def _slack(state, params, lp: LookaheadParams, keep_margin: bool = True):
    """f32[]: the smallest of (gap - required clearance) over the pedestrians of `state`.

    gap: pedestrian edge to the car body (m); the clearance is 0 behind the car's centre and
    at speeds up to ``margin_above_mps``. Negative: too close; inf: nobody present.
    """
    vp = params.sim.vehicle
    car = state.car
    local = to_local(state.peds.pos, car.pos, car.yaw)
    gap = ped_lib.body_gap(state.peds.pos, car.pos, car.yaw, vp)
    moving = car.speed > lp.margin_above_mps
    in_corridor = jnp.abs(local[:, 1]) <= 0.5 * vp.width_m + lp.corridor_m
    margin = jnp.where(moving, lp.margin_m + jnp.where(in_corridor, lp.margin_s * car.speed, 0.0),
                       0.0)
    need = jnp.where((local[:, 0] > 0.0) & keep_margin, margin, 0.0)
    return jnp.min(jnp.where(state.peds.active, gap - need, jnp.inf), initial=jnp.inf)


def _heedless(sim):
    """`sim` with walkers that neither stop at the kerb nor keep clear of the car (the naive
    roll-out: pedestrians walk their legs whatever the car does)."""
    walkers = ped_lib.WalkerParams(check_distance_m=0.0, body_clearance_m=0.0)
    return dataclasses.replace(sim, walkers=walkers)


def _rollout_slack(env, state, params, action, lp: LookaheadParams, naive: bool,
                   keep_margin: bool):
    """f32[]: the smallest slack of one roll-out (see :func:`clearance`)."""
    n = horizon_frames(lp, params.sim.vehicle, params.sim.fps)
    committed = lp.commit * lp.action_repeat
    actions = jnp.where(jnp.arange(n) < committed, action, FULL_BRAKE).astype(jnp.int32)
    sim_params = params.replace(sim=_heedless(params.sim)) if naive else params

    def frame(carry, a):
        st, worst, done = carry
        _, st, _, _, _, info = env._transition(None, st, a, sim_params)
        counts = ~done & (st.car.speed > 0.05) if naive else ~done
        slack = _slack(st, params, lp, keep_margin)
        return (st, jnp.where(counts, jnp.minimum(worst, slack), worst), done | info["goal"]), None

    start = (state, jnp.asarray(jnp.inf, jnp.float32), state.car.arrived)
    (_, worst, _), _ = jax.lax.scan(frame, start, actions)
    return worst


def clearance(env, state, params, action, lp: LookaheadParams):
    """(exact f32[], naive f32[]): the smallest slack (m) of roll-outs of `action`, then full
    brake, from `state`; > 0 (or inf) means clear.

    exact: the env's own roll-out, with the clearance for ``model == "exact"``, contact only
    for "both"; naive: the roll-out with walkers that ignore the car ("both"; inf for "exact").
    env: a crowdsim intersection env (its ``_transition``); state: its EnvState; action: i32[].
    Frames after the car reached its goal do not count.
    """
    exact = _rollout_slack(env, state, params, action, lp, False, lp.model == "exact")
    if lp.model == "exact":
        return exact, jnp.asarray(jnp.inf, jnp.float32)
    return exact, _rollout_slack(env, state, params, action, lp, True, True)


def lookahead_action(env, state, params, lp: LookaheadParams | None = None):
    """i32[]: the guide's action in `state` (an EnvState, or TrainingEnv's state with .inner).

    The highest throttle allowed by the cruise speed whose roll-outs are clear; if there is
    none, the action of the largest exact slack (the first, i.e. braking, among equals).
    """
    return lookahead_choice(env, state, params, lp)[0]


def lookahead_choice(env, state, params, lp: LookaheadParams | None = None):
    """(i32[] the guide's action, bool[4] each action's roll-outs clear) in `state`: what
    :func:`lookahead_action` returns, with the clearance of every action beside it."""
    lp = LookaheadParams() if lp is None else lp
    inner = getattr(state, "inner", state)
    acts = jnp.arange(N_ACTIONS)
    exact, naive = jax.vmap(lambda a: clearance(env, inner, params, a, lp))(acts)
    v = inner.car.speed
    target = jnp.minimum(lp.fast, params.route.advisory_speed[inner.car.seg])
    if lp.creep > 0:
        local = to_local(inner.peds.pos, inner.car.pos, inner.car.yaw)
        rear = 0.5 * params.sim.vehicle.length_m + ped_lib.RADIUS_M
        near = anyone_near(local, inner.peds.active, rear, lp.near_m)
        target = jnp.where(near, jnp.minimum(target, lp.creep), target)
    clear = (exact > 0.0) & (naive > 0.0)
    allowed = clear & (acts <= cruise_action(v, target))
    best = jnp.max(jnp.where(allowed, acts, -1))
    return jnp.where(best >= 0, best, jnp.argmax(exact)).astype(jnp.int32), clear
