"""The look-ahead driver: the fastest action whose emergency stop stays clear of every walker in
the true world, against a plain loop of the world's frame step; and in the engine."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import crowdsim
from crowdsim import pedestrians as ped_lib
from crowdsim import world as world_lib
from crowdsim.driver import cruise_action
from train.lookahead import LookaheadDriver, lookahead_action, nearest
from train.teacher import LOOKAHEAD_CLEARANCE_M, env_lookahead

HOLD = 3


@functools.cache
def _env():
    return crowdsim.make("intersection-3way")


look_jit = jax.jit(env_lookahead, static_argnums=2)
frame_jit = jax.jit(world_lib.frame_step, static_argnums=5)


def _states(n: int, seconds: float):
    """`n` 3-way env states after `seconds` of full throttle from their resets (keys 0..n-1)."""
    env, params = _env()
    step = jax.jit(env.step)
    out = []
    for i in range(n):
        _, st = env.reset(jax.random.key(i), params)
        for _ in range(int(seconds * params.sim.fps)):
            _, st, *_ = step(jax.random.key(0), st, jnp.int32(3), params)
        out.append(st)
    return out, params


def _walkers_at(peds, pos):
    """`peds` with only its first len(pos) slots in the scene, standing at `pos` f32[K, 2]
    (each walks on from there to its next destination, none an exit)."""
    k = pos.shape[0]
    on = jnp.arange(peds.active.shape[0]) < k
    return peds.replace(pos=peds.pos.at[:k].set(pos), dest=peds.dest.at[:k].set(pos),
                        active=on, present=on, appear_frame=jnp.where(on, 0, peds.appear_frame),
                        exit_dest=peds.exit_dest & ~on)


def _plan_is_safe_by_loop(st, params, action: int, hold: int = HOLD) -> bool:
    """Hold `action` for `hold` frames, then brake, 2.5 s more, one frame at a time: does the
    car keep LOOKAHEAD_CLEARANCE_M from every walker while it moves, and touch nobody?"""
    car, peds = st.car, st.peds
    for i in range(hold + int(round(2.5 * params.sim.fps))):
        act = jnp.int32(action if i < hold else 0)
        car, peds, gap = frame_jit(car, peds, st.time + i, act, params.scene, params.sim)
        keep = LOOKAHEAD_CLEARANCE_M if float(car.speed) > 0.0 else 0.0
        if bool(jnp.any(gap <= keep)):
            return False
    return True


@pytest.mark.parametrize("hold", [HOLD, 2 * HOLD])  # the decision; a plan one decision late
def test_the_choice_is_the_fastest_safe_action_of_a_plain_rollout(hold):
    states, params = _states(6, 4.0)
    scene = params.scene
    act = jax.jit(functools.partial(lookahead_action, hold=hold, slots=scene.n_slots,
                                    clearance_m=LOOKAHEAD_CLEARANCE_M), static_argnums=(5,))
    seen = set()
    for st in states:
        cap = int(cruise_action(st.car, params.route, params.sim.rule_driver))
        safe = [a for a in (1, 2, 3)
                if a <= cap and _plan_is_safe_by_loop(st, params, a, hold)]
        want = max(safe, default=0)
        got = act(st.car, st.peds, scene.route, scene.roads, scene.points, params.sim,
                  first_frame=st.time)
        assert int(got) == want
        seen.add(want)
    assert len(seen) >= 2  # the states are not all alike


def test_a_walker_just_ahead_means_brake_and_an_empty_road_means_cruise():
    (st,), params = _states(1, 3.0)
    assert float(st.car.speed) > 4.0
    c, s = jnp.cos(st.car.yaw), jnp.sin(st.car.yaw)
    ahead = st.car.pos + 3.5 * jnp.array([c, s])  # 1 m ahead of the bumper (4.5 m car)
    one = st.replace(peds=_walkers_at(st.peds, ahead[None]))
    assert int(look_jit(one, params, HOLD)) == 0
    off = jnp.zeros_like(st.peds.active)
    empty = st.replace(peds=st.peds.replace(active=off, present=off))
    want = int(cruise_action(st.car, params.route, params.sim.rule_driver))
    assert int(look_jit(empty, params, HOLD)) == want


def test_the_clearance_on_the_carriageway_only_passes_a_walker_off_it():
    (st,), params = _states(1, 3.0)
    scene = params.scene
    c, s = jnp.cos(st.car.yaw), jnp.sin(st.car.yaw)
    right = jnp.array([s, -c])
    # the first spot to the car's right, 6 m ahead, whose walker is off the carriageway
    for lateral in np.arange(0.0, 6.0, 0.05):
        spot = st.car.pos + 6.0 * jnp.array([c, s]) + lateral * right
        if not bool(ped_lib.touches_road(spot[None], st.peds.group[:1], scene)[0]):
            break
    else:
        raise AssertionError("the carriageway reaches 6 m to the car's right")
    one = _walkers_at(st.peds, spot[None])
    one = one.replace(on_road=jnp.zeros_like(one.on_road))  # off the carriageway, all of it
    gap_m = lateral - 0.5 * params.sim.vehicle.width_m - ped_lib.RADIUS_M
    assert gap_m > 0.0
    act = jax.jit(functools.partial(lookahead_action, hold=HOLD, slots=scene.n_slots,
                                    clearance_m=gap_m + 0.5), static_argnums=(5,),
                  static_argnames=("clear_on_road_only",))
    args = (st.car, one, scene.route, scene.roads, scene.points, params.sim)
    assert int(act(*args, first_frame=st.time)) == 0  # kept more than its gap from it: brake
    cap = int(cruise_action(st.car, params.route, params.sim.rule_driver))
    assert int(act(*args, clear_on_road_only=True, first_frame=st.time)) == cap


def test_nearest_keeps_the_closest_active_walkers_and_says_how_far_the_next_is():
    (st,), _ = _states(1, 0.0)
    n = st.peds.pos.shape[0]
    pos = jnp.stack([jnp.arange(n, dtype=jnp.float32) * 2.0 + 1.0, jnp.zeros(n)], axis=-1)
    active = jnp.arange(n) % 2 == 0  # odd slots are not in the scene
    peds = st.peds.replace(pos=pos[::-1], active=active[::-1])
    kept, left_out_m = nearest(peds, jnp.zeros(2), 3)
    active_x = np.sort(np.asarray(pos[::-1][:, 0])[np.asarray(active[::-1])])
    np.testing.assert_allclose(np.sort(np.asarray(kept.pos[:, 0])), active_x[:3])
    assert bool(jnp.all(kept.active))
    np.testing.assert_allclose(float(left_out_m), active_x[3])


def test_a_walker_left_out_within_reach_means_brake():
    states, params = _states(1, 3.0)
    st = states[0]
    act = jax.jit(functools.partial(lookahead_action, hold=HOLD, slots=1),
                  static_argnums=(5,))
    # two walkers 10 and 11 m to the car's left: the nearer kept, the other within reach
    left = jnp.array([-jnp.sin(st.car.yaw), jnp.cos(st.car.yaw)])
    peds = _walkers_at(st.peds, jnp.stack([st.car.pos + 10.0 * left, st.car.pos + 11.0 * left]))
    scene = params.scene
    assert int(act(st.car, peds, scene.route, scene.roads, scene.points, params.sim)) == 0
    alone = _walkers_at(st.peds, (st.car.pos + 10.0 * left)[None])
    assert int(act(st.car, alone, scene.route, scene.roads, scene.points, params.sim)) > 0


def test_in_the_engine_it_drives_the_town_without_a_collision():
    from crowdsim import rollout

    town = crowdsim.load_town()
    config = rollout.SimConfig()
    world = rollout.build_world(town, crowdsim.load_demand(), config)
    driver = LookaheadDriver(world.roads, world.points, config)
    grid = crowdsim.traversal_grid(town, paths=["A"], days=["Fri"], times=["17:00"])
    res = crowdsim.simulate_traversals(jax.random.key(3), town, grid, 4, driver=driver)
    assert int(res.collisions.sum()) == 0 and not res.stalled.any()
    assert float(res.min_gap_m.min()) > 0.0
