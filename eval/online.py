"""Online re-planning at a fork (the paper's future work): switch continuation on what is seen.

Model. The offline planner picks a path for (day, time) from the risk cube. Where that path
shares its first waypoints with other paths (in town05 paths B and C share the leg south to
(-1.75, -1.75); A shares nothing and is settled at the start) the last shared waypoint is a
*fork* and the paths sharing the prefix are the *continuations*. The car drives the planned path;
at the first whole second at which it is within ``decide_before_m`` of the fork (before it slows
for the turn, so its state fits every continuation) it decides:

* Observed: every landmark whose centre (mean of its spawn points) lies within
  ``sensing_radius_m`` of the fork; the car sees all of its pedestrians: how many there are,
  where they are, and where each walks now and how fast (position and velocity). Their later
  destinations are unknown and re-drawn in every forward run. In town05 at 60 m these are the
  houses on West Road (id 9, beside B) and the bank on Main Street (id 2, beside C).
* Not observed: every other landmark; its pedestrians are drawn from the demand profile as at the
  start of a Monte Carlo run (an unmodelled crowd there stays unknown to the planner).
* Forward runs: for each continuation c, K runs from the car's current state (position, heading,
  speed, progress carried onto c's route) with the observed pedestrians fixed and the unobserved
  ones drawn afresh, simulated with the same frame dynamics, driver and per-second sampling as
  the Monte Carlo engine until arrival or the horizon. The remaining risk of c is the mean over
  the K runs of sum_i L_i * P(Accident | I_i) over the seconds from the decision on (paper Eqs.
  1-4, the same :func:`eval.risk.per_run_risk` as the offline cube, with the run's weather).
* Decision: switch to the continuation of least remaining risk when it is below
  (1 - hysteresis) x that of the planned continuation; otherwise keep the plan. One decision per
  traversal (town05 has one fork; merges, such as A and C on North Avenue, are not decisions).

The driven world is one per run: the crowd of every landmark relevant to any continuation is
drawn once (or planted: a fixed count, possibly above the landmark's maximum), so the offline
continuation and the online one are driven through the same pedestrians, after the same prefix.
Randomness: run r's world and forward runs come from its key only; same key, same result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from crowdsim import pedestrians as ped_lib
from crowdsim.rollout import (
    SimConfig,
    advance_second,
    build_world,
    horizon_seconds,
    relevant_landmarks,
    start_carry,
)
from crowdsim.town import Town
from crowdsim.vehicle import start_on
from eval.config import ConfigError
from eval.risk import per_run_risk


@dataclass(frozen=True)
class OnlineConfig:
    """Settings of the online planner (metres, runs, a fraction)."""

    forward_runs: int = 8  # K forward runs per continuation at a decision
    sensing_radius_m: float = 60.0  # landmarks with their centre this close to the fork are seen
    decide_before_m: float = 20.0  # decide this far before the fork (> the turn's slow-down)
    hysteresis: float = 0.1  # switch only if the best is this fraction below the plan

    def __post_init__(self):
        k = self.forward_runs
        if not isinstance(k, int) or isinstance(k, bool) or k < 1:
            raise ConfigError(f"--forward-runs: must be a positive integer (got {k!r})")
        for opt, v in (("--sensing-radius", self.sensing_radius_m),
                       ("--decide-before", self.decide_before_m)):
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"{opt}: must be a non-negative number of metres (got {v!r})")
        h = self.hysteresis
        if not isinstance(h, (int, float)) or not 0.0 <= h < 1.0:
            raise ConfigError(f"--hysteresis: must lie in [0, 1) (got {h!r})")


@dataclass(frozen=True)
class DecisionPoint:
    """Where the planned path forks: its continuations (planned first) and what is seen there."""

    candidates: tuple[int, ...]  # path indices; candidates[0] is the planned path
    fork_xy: tuple[float, float]  # metres
    decide_at_m: float  # progress along the planned path at which to decide; inf: never
    observed: tuple[int, ...]  # landmark indices seen at the decision
    landmarks: tuple[int, ...]  # landmarks relevant to any continuation (simulated)


FORK_STEP_M = 0.5  # resolution of the search for where two paths part
FORK_TOLERANCE_M = 1e-3


def _at(wp: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points f64[N, 2] at arc lengths `s` (metres) along the polyline `wp`."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wp, axis=0), axis=1))])
    return np.stack([np.interp(s, cum, wp[:, 0]), np.interp(s, cum, wp[:, 1])], axis=-1)


def shared_length(a: np.ndarray, b: np.ndarray) -> float:
    """Arc length (metres, to FORK_STEP_M) over which polylines `a` and `b` coincide from the
    start; 0 when they start apart."""
    length = min(np.sum(np.linalg.norm(np.diff(w, axis=0), axis=1)) for w in (a, b))
    s = np.arange(0.0, length + 1e-9, FORK_STEP_M)
    apart = np.linalg.norm(_at(a, s) - _at(b, s), axis=1) > FORK_TOLERANCE_M
    return 0.0 if apart[0] else float(s[np.argmax(apart) - 1] if apart.any() else s[-1])


def _centre(town: Town, i: int) -> np.ndarray:
    return town.landmarks[i].spawn_points.mean(axis=0)


def decision_point(
    town: Town, plan: str, config: OnlineConfig, sim: SimConfig | None = None
) -> DecisionPoint:
    """The first fork of path `plan` with the paths that share its prefix (none: no decision)."""
    sim = sim or SimConfig()
    town.path(plan)  # fails with a clear message on an unknown path
    p = town.path_names.index(plan)
    wp = town.paths[p].waypoints
    shared = {q: shared_length(wp, o.waypoints) for q, o in enumerate(town.paths) if q != p}
    shared = {q: s for q, s in shared.items() if s > 0.0}
    if not shared:
        lms = tuple(relevant_landmarks(town, plan, sim.relevance_margin_m))
        return DecisionPoint((p,), tuple(map(float, wp[0])), math.inf, (), lms)
    s_fork = min(shared.values())
    cands = (p,) + tuple(q for q, s in sorted(shared.items()) if s >= s_fork)
    fork = _at(wp, np.array([s_fork]))[0]
    lms = sorted({i for c in cands
                  for i in relevant_landmarks(town, town.path_names[c], sim.relevance_margin_m)})
    seen = tuple(i for i in lms
                 if np.linalg.norm(_centre(town, i) - fork) <= config.sensing_radius_m)
    return DecisionPoint(cands, (float(fork[0]), float(fork[1])),
                         max(0.0, s_fork - config.decide_before_m), seen, tuple(lms))


@dataclass(frozen=True)
class _Layout:
    """Pedestrian slots of the driven world: landmark and rank of each, per-continuation subsets."""

    group: np.ndarray  # i32[P] landmark index of each slot
    rank: np.ndarray  # i32[P] index of the slot within its landmark
    observed: np.ndarray  # bool[P] slot of an observed landmark
    subsets: tuple  # per candidate, i32[P_c] slots of landmarks relevant to it


def _layout(town: Town, dp: DecisionPoint, capacity, sim: SimConfig) -> _Layout:
    group, rank = [], []
    for i in dp.landmarks:
        n = max(town.landmarks[i].max_pedestrians, int(capacity[i]))
        group += [i] * n
        rank += list(range(n))
    group, rank = np.array(group, np.int32), np.array(rank, np.int32)
    subsets = []
    for c in dp.candidates:
        rel = relevant_landmarks(town, town.path_names[c], sim.relevance_margin_m)
        subsets.append(np.flatnonzero(np.isin(group, rel)).astype(np.int32))
    return _Layout(group, rank, np.isin(group, dp.observed), tuple(subsets))


@struct.dataclass
class _Lane:
    """One run in flight (as in the engine): frame state plus per-second samples so far."""

    carry: object  # crowdsim.rollout carry: car, peds, touching, collisions, frames, gaps
    path_i: jax.Array  # i32[]
    sec: jax.Array  # i32[] whole seconds simulated
    near: jax.Array  # i32[S] pedestrians within near_radius_m at each second
    valid: jax.Array  # bool[S]

    def live(self):
        return ~self.carry.car.arrived & (self.sec < self.near.shape[-1])


def _second(lane: _Lane, world, driver, config: SimConfig) -> _Lane:
    """Sample the pedestrians near the car, then simulate one second of frames."""
    return advance_second(lane, world, driver, config)


def _drive(lane: _Lane, world, driver, config, stop_m=math.inf) -> _Lane:
    """Run `lane` second by second until it arrives, hits the horizon or passes `stop_m`."""
    return jax.lax.while_loop(
        lambda ln: ln.live() & (ln.carry.car.progress_m < stop_m),
        lambda ln: _second(ln, world, driver, config), lane,
    )


def _onto(lane: _Lane, path_i: int, subset, world, peds=None, touching=None, fresh_samples=False):
    """The lane continued on path `path_i` with the pedestrian slots `subset` (car carried over)."""
    carry = lane.carry
    peds = carry.peds if peds is None else peds
    touching = carry.touching if touching is None else touching
    route = jax.tree.map(lambda x: x[path_i], world.routes)
    seg = jnp.clip(jnp.floor(carry.car.progress_m / route.spacing_m), 0, route.n - 2)
    car = carry.car.replace(seg=seg.astype(jnp.int32))
    carry = carry.replace(car=car, peds=jax.tree.map(lambda x: x[subset], peds),
                          touching=touching[subset])
    near, valid = lane.near, lane.valid
    if fresh_samples:
        near, valid = jnp.zeros_like(near), jnp.zeros_like(valid)
    return lane.replace(carry=carry, path_i=jnp.int32(path_i), near=near, valid=valid)


def _draw(key, lay: _Layout, day, time, plant, world, max_peds):
    """Pedestrians of every slot: planted counts where plant[l] >= 0, else from the demand.

    Slot (landmark l, rank k) draws from fold_in(fold_in(key, l), k) only, so a run's crowd does
    not depend on the slot layout (e.g. on the room kept for a planted crowd).
    """
    plant, max_peds = jnp.asarray(plant), jnp.asarray(max_peds)

    def one(g, r):
        k_count, k_spawn = jax.random.split(jax.random.fold_in(jax.random.fold_in(key, g), r))
        drawn = (r < max_peds[g]) & (jax.random.uniform(k_count) < world.presence[g, day, time])
        active = jnp.where(plant[g] >= 0, r < plant[g], drawn)
        seed = jax.random.bits(k_spawn, (2,), jnp.uint32)
        return ped_lib.place(seed, jnp.uint32(0), g, active, jnp.int32(0), world.scene(0))

    return jax.vmap(one)(jnp.asarray(lay.group), jnp.asarray(lay.rank))


def make_online_sim(town: Town, demand, dp: DecisionPoint, *, capacity=None, online=None,
                    sim=None, driver=None, loss=None, mesh=None):
    """A jitted batch function for traversals planned on path dp.candidates[0].

    f(keys[R], day i32[R], time i32[R], night i32[R], weekday i32[R], weather i32[R],
      plant i32[R, L], table f32[4, 2, 4, 4]) -> dict of arrays with a leading run axis R:
    ``offline_*`` and ``online_*`` (near i32[S], valid bool[S], collisions, duration_s, stalled,
    min_gap_m), ``chosen`` i32 (index into dp.candidates), ``estimate`` f32[C] remaining risk
    (dollars) of each continuation, ``decided`` bool (the decision point was reached).
    `capacity` i32[L]: pedestrian slots per landmark (>= its maximum; room for planted crowds:
    a planted count above it is cut to it). plant i32[R, L]: pedestrians planted per landmark,
    -1 to draw from the demand.
    `mesh` (a ``jax.sharding.Mesh`` with one axis "runs"): the runs split over its devices,
    each device driving its own share in its own loops (R a multiple of the devices), as
    ``crowdsim.simulate_traversals`` does; the same results as on one device.
    """
    from crowdsim.driver import make_rule_based_driver
    from eval.loss import LifeLoss

    online = online or OnlineConfig()
    sim = sim or SimConfig()
    driver = driver or make_rule_based_driver(sim.rule_driver, sim.vehicle)
    loss = loss or LifeLoss()
    maxima = np.array([lm.max_pedestrians for lm in town.landmarks], np.int32)
    capacity = maxima if capacity is None else np.maximum(np.asarray(capacity), maxima)
    lay = _layout(town, dp, capacity, sim)
    world = build_world(town, demand, sim)
    n_sec = horizon_seconds(town, sim)
    max_peds = jnp.asarray(maxima)
    observed = jnp.asarray(lay.observed)
    cands, K, h = dp.candidates, online.forward_runs, online.hysteresis

    def risk(lane, night, weekday, weather, table):
        return per_run_risk(lane.near[None, None], lane.valid[None, None], night[None],
                            weekday[None], weather[None, None], table, loss)[0, 0]

    def one(key, day, time, night, weekday, weather, plant, table):
        k_world, k_fwd = jax.random.split(key)
        peds = _draw(k_world, lay, day, time, plant, world, max_peds)
        route = jax.tree.map(lambda x: x[cands[0]], world.routes)
        lane = _Lane(start_carry(start_on(route), peds), jnp.int32(cands[0]), jnp.int32(0),
                     jnp.zeros(n_sec, jnp.int32), jnp.zeros(n_sec, bool))
        lane = _drive(lane, world, driver, sim, stop_m=dp.decide_at_m)
        decided = lane.live()
        estimate = jnp.zeros(len(cands), jnp.float32)
        if len(cands) > 1:
            def forward(k, ci):
                k_draw, k_seed = jax.random.split(k)
                fresh = _draw(k_draw, lay, day, time, jnp.full_like(plant, -1), world, max_peds)
                real = lane.carry.peds.replace(
                    seed=jax.random.bits(k_seed, lay.group.shape, dtype=jnp.uint32))
                mix = jax.tree.map(
                    lambda r, f: jnp.where(observed.reshape((-1,) + (1,) * (r.ndim - 1)), r, f),
                    real, fresh)
                f_lane = _onto(lane, cands[ci], lay.subsets[ci], world, peds=mix,
                               touching=lane.carry.touching & observed, fresh_samples=True)
                f_lane = _drive(f_lane, world, driver, sim)
                return risk(f_lane, night, weekday, weather, table)

            est = []
            for ci in range(len(cands)):
                ks = jax.vmap(lambda k, ci=ci: jax.random.fold_in(k_fwd, ci * 1_000_003 + k))(
                    jnp.arange(K, dtype=jnp.uint32))
                est.append(jnp.mean(jax.vmap(lambda k, ci=ci: forward(k, ci))(ks)))
            estimate = jnp.stack(est)
        best = jnp.argmin(estimate)
        switch = decided & (estimate[best] < (1.0 - h) * estimate[0])
        chosen = jnp.where(switch, best, 0).astype(jnp.int32)
        outs = []
        for ci in range(len(cands)):
            c_lane = _drive(_onto(lane, cands[ci], lay.subsets[ci], world), world, driver, sim)
            cr = c_lane.carry
            outs.append({"near": c_lane.near, "valid": c_lane.valid,
                         "collisions": cr.collisions,
                         "duration_s": cr.frames.astype(jnp.float32) / sim.fps,
                         "stalled": ~cr.car.arrived, "min_gap_m": cr.min_gap})
        res = {"chosen": chosen, "estimate": estimate, "decided": decided}
        for name in outs[0]:
            stacked = jnp.stack([o[name] for o in outs])
            res["offline_" + name] = stacked[0]
            res["online_" + name] = stacked[chosen]
        return res

    batched = jax.vmap(one, in_axes=(0, 0, 0, 0, 0, 0, 0, None))
    if mesh is None:
        return jax.jit(batched)
    from crowdsim.rollout import jit_per_device

    return jit_per_device(batched, mesh, (True,) * 7 + (False,))
