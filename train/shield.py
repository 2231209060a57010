"""A safety shield for a learned controller that reads only the controller's own grid.

The Q-network proposes an action; the shield plays it forward (``commit`` decisions of it, then
full brake, as :func:`train.lookahead.clearance` does) on a state rebuilt from the observation
alone, and keeps it only if that roll-out stays clear. Otherwise it takes the look-ahead's own
action on that state, never a higher throttle than the one proposed. Nothing privileged is read:
the rebuilt state holds

- the ego car as it knows itself (position, heading, speed, its own route), and
- one pedestrian per marked cell of the 7-layer grid (``ObsConfig(subcell=True, velocity=True)``),
  at the cell centre plus its sub-cell offset (its true position, up to float rounding), walking
  on in a straight line at its observed velocity; one standing still (waiting for the car)
  walks on along its observed heading (layer 2) at ``wait_speed`` m/s (default 1.8, the fastest
  walking speed) once the pedestrians' own rules let it.

What the grid cannot show is what the shield cannot know: where a pedestrian turns next, anybody
outside the 20 m x 15 m ROI, later arrivals. The roll-out's pedestrians keep the simulator's
walker rules (they stop and check at the kerb and never walk into the car's body), which a car
can see pedestrians follow.

Within the ROI the rebuilt world holds the pedestrians (one per cell, the ``n_slots`` nearest)
at their true positions and walking velocities, so on it the look-ahead sees the present as the
privileged look-ahead does; what it assumes of the future (straight legs, ``wait_speed``) is
where the two differ.

A controller's description names its shield (``"shield"``: the look-ahead's settings,
``wait_speed``, ``n_slots``; :meth:`Shield.as_meta`): ``python -m train.shield`` attaches one,
``TrainConfig.shield`` trains behind one. The shipped controller's shield keeps 0.1 m + 0.1 s x
speed from everybody ahead at every speed (``margin_above_mps`` 0) with ``model = "exact"``,
``commit = 2`` and ``creep = 4`` (``train/data/controller.json``).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from crowdsim import pedestrians as ped_lib
from crowdsim.observation import (
    OCCUPANCY,
    OFFSET_ACROSS,
    OFFSET_ALONG,
    REL_HEADING,
    ObsConfig,
    footprint_mask,
)

VELOCITY_ALONG, VELOCITY_ACROSS = 5, 6  # layers of the 7-layer grid (offsets, then velocities)
SHIELD_GRID = ObsConfig(subcell=True, velocity=True)


@struct.dataclass
class SeenPedestrians:
    """Pedestrians read back from a grid, in the ego frame (x ahead, y left), nearest first."""

    pos: jax.Array  # f32[K, 2] m, centre
    vel: jax.Array  # f32[K, 2] m/s, walking velocity (0 while waiting)
    heading: jax.Array  # f32[K, 2] unit vector of the walking direction (layer 2)
    valid: jax.Array  # bool[K]


def check_grid(config: ObsConfig) -> None:
    """Raise ValueError unless `config` carries the offsets and velocities the shield reads."""
    if not (config.subcell and config.velocity):
        raise ValueError(f"shield: needs the 7-layer grid (obs subcell=True, velocity=True); got "
                         f"subcell={config.subcell}, velocity={config.velocity}")


def decode_grid(grid, config: ObsConfig, footprint: np.ndarray, n_slots: int) -> SeenPedestrians:
    """The pedestrians a single grid f32[7, rows, cols] shows, the `n_slots` nearest ones.

    A cell holds a pedestrian when its occupancy is set outside the ego footprint, or inside it
    with any other layer non-zero. footprint: bool[rows, cols] (:func:`footprint_mask`).
    """
    check_grid(config)
    n_layers = grid.shape[0]
    cells = grid.reshape(n_layers, -1)
    occupied = cells[OCCUPANCY] > 0.5
    marked = jnp.any(cells[1:] != 0.0, axis=0)
    is_ped = occupied & (~jnp.asarray(footprint.reshape(-1)) | marked)
    idx = jnp.arange(cells.shape[1])
    row, col = idx // config.n_cols, idx % config.n_cols
    cm = config.cell_m
    x = config.ahead_m - (row + 0.5) * cm + cells[OFFSET_ALONG] * cm
    y = 0.5 * config.width_m - (col + 0.5) * cm + cells[OFFSET_ACROSS] * cm
    dist2 = x * x + y * y
    _, pick = jax.lax.top_k(jnp.where(is_ped, -dist2, -jnp.inf), n_slots)
    angle = jnp.deg2rad(cells[REL_HEADING, pick])
    return SeenPedestrians(
        pos=jnp.stack([x[pick], y[pick]], -1),
        vel=jnp.stack([cells[VELOCITY_ALONG, pick], cells[VELOCITY_ACROSS, pick]], -1),
        heading=jnp.stack([jnp.cos(angle), jnp.sin(angle)], -1),
        valid=is_ped[pick],
    )


def seen_as_pedestrians(seen: SeenPedestrians, car_pos, car_yaw, wait_speed: float, scene,
                        walk_m: float = 60.0) -> ped_lib.Pedestrians:
    """World-frame :class:`Pedestrians` (K slots) walking straight on from what was seen: each
    towards a point `walk_m` metres along its velocity (its heading while it waits)."""
    c, s = jnp.cos(car_yaw), jnp.sin(car_yaw)

    def to_world(v):  # ego-frame vectors f32[K, 2] -> world frame
        return jnp.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], -1)

    speed = jnp.sqrt(jnp.sum(seen.vel * seen.vel, axis=-1))
    walking = speed > 1e-3
    direction = jnp.where(walking[:, None], seen.vel / jnp.maximum(speed, 1e-6)[:, None],
                          seen.heading)
    pos = car_pos + to_world(seen.pos)
    return ped_lib.walking(pos, pos + walk_m * to_world(direction),
                           jnp.where(walking, speed, jnp.float32(wait_speed)), scene, seen.valid)


@struct.dataclass
class Shield:
    """The shield of one controller: the look-ahead's settings and the rebuilt world's template.

    lookahead: :class:`train.lookahead.LookaheadParams` (clearance, commit, creep);
    wait_speed: m/s a waiting pedestrian is assumed to walk at once it goes on;
    n_slots: pedestrians read from the grid (the nearest ones).
    """

    lookahead: object = struct.field(pytree_node=False)
    wait_speed: float = struct.field(pytree_node=False, default=1.8)
    n_slots: int = struct.field(pytree_node=False, default=64)

    def __post_init__(self):
        if not (math.isfinite(self.wait_speed) and self.wait_speed >= 0):
            raise ValueError(f"shield: wait_speed must be a finite number >= 0 (got "
                             f"{self.wait_speed!r})")
        if not (isinstance(self.n_slots, int) and self.n_slots >= 1):
            raise ValueError(f"shield: n_slots must be a positive integer (got {self.n_slots!r})")

    def as_meta(self) -> dict:
        """The shield as plain JSON fields (the look-ahead's, bar ``action_repeat``, and ours)."""
        lp = {f.name: getattr(self.lookahead, f.name) for f in dataclasses.fields(self.lookahead)
              if f.name != "action_repeat"}
        return {**lp, "wait_speed": self.wait_speed, "n_slots": self.n_slots}

    @classmethod
    def from_meta(cls, meta: dict, action_repeat: int) -> Shield:
        """The shield of :meth:`as_meta`'s fields (any left out take their defaults); raises
        ValueError naming an unknown field."""
        from train.lookahead import LookaheadParams

        lp_names = {f.name for f in dataclasses.fields(LookaheadParams)} - {"action_repeat"}
        unknown = set(meta) - lp_names - {"wait_speed", "n_slots"}
        if unknown:
            raise ValueError(f"shield: unknown fields {sorted(unknown)} (known: "
                             f"{sorted(lp_names | {'wait_speed', 'n_slots'})})")
        lp = LookaheadParams(action_repeat=action_repeat,
                             **{k: v for k, v in meta.items() if k in lp_names})
        return cls(lookahead=lp, wait_speed=float(meta.get("wait_speed", 1.8)),
                   n_slots=int(meta.get("n_slots", 64)))


def rebuilt_state(shield: Shield, obs, car, env_params):
    """(EnvState, EnvParams) of the world as the grid shows it: the ego `car` (its route in
    `env_params`), the grid's pedestrians in ``shield.n_slots`` slots, all present."""
    from crowdsim.env import EnvState

    config = env_params.obs
    vp = env_params.sim.vehicle
    footprint = footprint_mask(config, vp.length_m, vp.width_m)
    seen = decode_grid(obs.grid, config, footprint, shield.n_slots)
    peds = seen_as_pedestrians(seen, car.pos, car.yaw, shield.wait_speed, env_params.scene)
    scene = env_params.scene.replace(slot_arrival_step=jnp.zeros(shield.n_slots, jnp.int32))
    params = env_params.replace(scene=scene)
    zero = jnp.asarray(0.0, jnp.float32)
    state = EnvState(car=car, peds=peds, touching=jnp.zeros(shield.n_slots, bool),
                     time=jnp.asarray(0, jnp.int32),
                     speeding=jnp.asarray(False), min_gap_m=jnp.asarray(jnp.inf, jnp.float32),
                     gap_sum_m=zero, gap_steps=jnp.asarray(0, jnp.int32), speed_sum=zero,
                     episode_return=zero)
    return state, params


def shielded_action(shield: Shield, env, obs, car, env_params, proposed):
    """(i32[] action, bool[] overridden) for one car.

    `proposed` (i32[]) is kept when its roll-out on the rebuilt state is clear; otherwise the
    look-ahead's action on that state, capped at `proposed` (the shield only ever slows down).
    env: an intersection env (its ``_transition`` plays the roll-outs); car: the ego's
    :class:`crowdsim.vehicle.Vehicle`; env_params: params whose ``route`` is the car's and whose
    ``obs`` is the 7-layer grid of `obs` (:class:`Observation`).
    """
    from train.lookahead import lookahead_choice

    state, params = rebuilt_state(shield, obs, car, env_params)
    plan, clear = lookahead_choice(env, state, params, shield.lookahead)
    ok = clear[proposed]
    return jnp.where(ok, proposed, jnp.minimum(plan, proposed)).astype(jnp.int32), ~ok


def attach_shield(src, dst, shield: Shield, q_tolerance: float | None = None) -> None:
    """Copy the controller at `src` (``.msgpack`` + ``.json``) to `dst` with `shield` (and
    `q_tolerance`, unless None: keep the source's) in its description; the weights are
    unchanged. Each file is written atomically."""
    from train.controller import check_q_tolerance, copy_controller

    extra = {} if q_tolerance is None else {"q_tolerance": check_q_tolerance(q_tolerance)}
    copy_controller(src, dst, shield=shield.as_meta(), shield_source=str(src), **extra)


def main(argv=None) -> int:
    """``python -m train.shield SRC.msgpack --out DST.msgpack [look-ahead options]
    [--q-tolerance X] [--validate N]``: give a controller a shield (and an action rule) and
    optionally score it on N validation episodes of the 3-way intersection (``train.select``'s,
    never the test episodes)."""
    import argparse
    import sys

    from train.lookahead import LookaheadParams

    ap = argparse.ArgumentParser(prog="python -m train.shield", description=main.__doc__)
    ap.add_argument("src", help="a controller .msgpack (with its .json beside it)")
    ap.add_argument("--out", required=True, help="where the shielded controller is written")
    defaults = LookaheadParams()
    for name in ("commit", "margin_m", "margin_s", "margin_above_mps", "corridor_m", "creep",
                 "fast", "near_m"):
        kind = int if name == "commit" else float
        ap.add_argument(f"--{name.replace('_', '-')}", dest=name, type=kind,
                        default=getattr(defaults, name), help=f"default {getattr(defaults, name)}")
    ap.add_argument("--model", choices=("both", "exact"), default=defaults.model,
                    help="roll-outs that must be clear (train.lookahead), default both")
    ap.add_argument("--wait-speed", type=float, default=1.8)
    ap.add_argument("--n-slots", type=int, default=64)
    ap.add_argument("--q-tolerance", type=float, default=None,
                    help="the network's action rule: the fastest action within this of the best "
                         "Q-value (default: keep the source's; 0: greedy)")
    ap.add_argument("--validate", type=int, default=0, help="validation episodes (0: none)")
    args = ap.parse_args(argv)
    try:
        from train.controller import load_controller

        repeat = load_controller(args.src).action_repeat
        lp = LookaheadParams(commit=args.commit, action_repeat=repeat, fast=args.fast,
                             margin_m=args.margin_m, margin_s=args.margin_s,
                             margin_above_mps=args.margin_above_mps, corridor_m=args.corridor_m,
                             creep=args.creep, near_m=args.near_m, model=args.model)
        attach_shield(args.src, args.out, Shield(lookahead=lp, wait_speed=args.wait_speed,
                                                 n_slots=args.n_slots), args.q_tolerance)
        print(f"wrote {args.out}")
        if args.validate:
            import crowdsim
            from train.evaluate import evaluate_controller, figures
            from train.select import SCENARIO, VALIDATION_SEED, score

            env, params = crowdsim.make(SCENARIO)
            fig = figures(evaluate_controller(load_controller(args.out), env, params,
                                              jax.random.key(VALIDATION_SEED), args.validate))
            print(f"validation {args.validate} episodes of {SCENARIO}: collision-free "
                  f"{100 * fig['collision_free']:.1f}%, success {100 * fig['success']:.1f}%, "
                  f"time-out {100 * fig['timeout']:.1f}%, crossing time "
                  f"{fig['crossing_time_s']:.2f} s, score {score(fig, 3.0):.3f}")
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
