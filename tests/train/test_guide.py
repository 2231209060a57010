"""The scripted exploration guide: brakes for someone ahead, creeps near people, else drives."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

import crowdsim
from crowdsim.geometry import to_local
from train.guide import GuideParams, env_guide


@functools.cache
def _env():
    """The 3-way env, made once (its jitted reset is compiled per env object)."""
    return crowdsim.make("intersection-3way")


def _state_with_ped(offset_xy, speed_mps):
    """The 3-way env at reset, the car at `speed_mps`, one pedestrian at `offset_xy` metres in
    the car frame (x forward), everyone else switched off."""
    env, params = _env()
    _, st = env.reset(jax.random.key(0), params)
    return _place_ped(st, np.asarray(offset_xy, np.float32), np.float32(speed_mps)), params


# The guide as one compiled program (eager, each of its many ops compiles on its own).
guide_jit = jax.jit(env_guide, static_argnums=2)


@jax.jit  # one program for the set-up (eager, each op would compile on its own)
def _place_ped(st, offset_xy, speed_mps):
    car = st.car.replace(speed=speed_mps)
    c, s = jnp.cos(car.yaw), jnp.sin(car.yaw)
    x, y = offset_xy
    world = car.pos + jnp.array([c * x - s * y, s * x + c * y])
    peds = st.peds.replace(
        pos=st.peds.pos.at[0].set(world), dest=st.peds.dest.at[0].set(world),
        active=jnp.zeros_like(st.peds.active).at[0].set(True))
    return st.replace(car=car, peds=peds)


def test_guide_actions():
    g = GuideParams()  # creep 4 m/s within near_m = 6 m, corridor half width 1.0 + 0.5 m
    cases = [((4.0, 0.0), 3.0, 0),  # in the corridor, 4 m ahead at 3 m/s: brake
             ((5.5, 0.0), 3.5, 2),  # 5.5 m ahead: beyond the stopping distance, near: creep
             ((4.0, 3.0), 1.0, 3),  # near but beside the corridor, slow: accelerate to creep
             ((4.0, 3.0), 4.5, 1),  # near, above the creep speed: decelerate
             ((-4.0, 0.0), 6.0, 3),  # behind the car: no reason to creep, drive on
             ((0.0, 40.0), 2.0, 3)]  # nobody within near_m: drive on
    for offset, v, want in cases:
        st, params = _state_with_ped(offset, v)
        assert int(guide_jit(st, params, g)) == want, (offset, v)


def test_guide_corridor_bends_with_the_turn():
    # The car at the start of the left turn, going straight; a pedestrian on the path 5 m on
    # (2.2 m to the left of the straight line ahead, out of a straight corridor): brake.
    st, params = _state_with_ped((0.0, 40.0), 4.0)
    xy = np.asarray(params.route.xy[: int(params.route.n)])
    heading = np.arctan2(*np.diff(xy, axis=0)[:, ::-1].T)
    start = int(np.argmax(np.abs(heading - heading[0]) > np.deg2rad(1.0))) - 1
    car = st.car.replace(pos=params.route.xy[start], seg=jnp.int32(start),
                         progress_m=jnp.float32(start * float(params.route.spacing_m)))
    on_path = params.route.xy[start + 5]
    lateral = float(np.asarray(to_local(on_path, car.pos, car.yaw))[1])
    assert lateral > 1.5  # outside a straight corridor of half width 1.5 m
    peds = st.peds.replace(pos=st.peds.pos.at[0].set(on_path),
                           dest=st.peds.dest.at[0].set(on_path))
    assert int(guide_jit(st.replace(car=car, peds=peds), params)) == 0


def test_guide_runs_batched_in_the_trainer_config():
    env, params = _env()
    _, st = jax.vmap(env.reset, (0, None))(jax.random.split(jax.random.key(1), 5), params)
    a = np.asarray(jax.jit(jax.vmap(env_guide, (0, None)))(st, params))
    assert a.shape == (5,) and ((a >= 0) & (a < 4)).all()


@jax.jit
def _waiting_at_kerb(st, wait_s, on_road):
    """`st` with walker 0 waiting at the kerb for `wait_s` s (off the carriageway unless
    `on_road`)."""
    peds = st.peds.replace(wait_s=st.peds.wait_s.at[0].set(wait_s),
                           waiting=st.peds.waiting.at[0].set(wait_s > 0),
                           on_road=st.peds.on_road.at[0].set(on_road))
    return st.replace(peds=peds)


def test_with_yield_kerb_a_walker_waiting_at_the_kerb_does_not_make_it_brake():
    """4 m ahead in the corridor at 3 m/s: the default guide brakes for anyone; with yield_kerb
    it creeps past a walker that waits at the kerb (wait_s > 0, off the carriageway), and still
    brakes for one that has not started waiting or stands on the carriageway."""
    st, params = _state_with_ped((4.0, 0.0), 3.0)
    g, yields = GuideParams(), GuideParams(yield_kerb=True)
    kerb = _waiting_at_kerb(st, np.float32(1.0), False)
    assert int(guide_jit(kerb, params, g)) == 0
    assert int(guide_jit(kerb, params, yields)) == 3  # near: creep (4 m/s) from 3 m/s
    assert int(guide_jit(_waiting_at_kerb(st, np.float32(0.0), False), params, yields)) == 0
    assert int(guide_jit(_waiting_at_kerb(st, np.float32(1.0), True), params, yields)) == 0


def test_the_trainers_guide_yields_at_the_kerb_with_guide_yield_kerb():
    """train.dqn.make_guide builds the guide from the config: with guide_yield_kerb it creeps
    past the kerb-waiting walker (as GuideParams(yield_kerb=True) does), without it it brakes."""
    from train.config import TrainConfig
    from train.dqn import make_guide

    st, params = _state_with_ped((4.0, 0.0), 3.0)
    kerb = _waiting_at_kerb(st, np.float32(1.0), False)
    plain = jax.jit(make_guide(TrainConfig()))
    yields = jax.jit(make_guide(TrainConfig(guide_yield_kerb=True)))
    assert int(plain(kerb, params)) == 0 and int(yields(kerb, params)) == 3
