import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import crowdsim
from crowdsim import pedestrians as P
from crowdsim import rollout, vehicle
from crowdsim.driver import (
    ACCELERATE_2,
    DECELERATE,
    FULL_BRAKE,
    DriverInput,
    make_rule_based_driver,
)
from crowdsim.geometry import point_polyline_distance
from crowdsim.scenarios import make_params

CFG = rollout.SimConfig()


@pytest.fixture(scope="module")
def town():
    return crowdsim.load_town()


@pytest.fixture(scope="module")
def world(town):
    return rollout.build_world(town, crowdsim.load_demand(), CFG)


def test_throttle_of_the_papers_actions():
    np.testing.assert_allclose(vehicle.throttle_of(jnp.arange(4)), [-1.0, -0.4, 0.2, 1.0])


# The set-up jitted: one program each rather than one per jnp op.
_init_run = jax.jit(rollout.init_run, static_argnums=(1, 2, 3))


@functools.cache
def _walking_in_town():
    scene = make_params("town").scene
    return jax.jit(lambda xy: P.walking(xy, xy + 1e-3, 0.0, scene))


def _standing(xy):
    """Pedestrians that stand still at the given points f[N, 2]."""
    return _walking_in_town()(np.asarray(xy, np.float32))


def _drive(world, path_i, peds, driver, config, n_frames):
    car, _, scene = _init_run(jax.random.key(0), path_i, 0, 0, world)
    carry = rollout.start_carry(car, peds)

    def frame(c, _):
        c = rollout.frame_step(c, scene, driver, config)
        return c, (c.car.progress_m, c.car.pos, c.car.speed)

    return jax.jit(lambda c: jax.lax.scan(frame, c, None, length=n_frames))(carry)


@pytest.mark.parametrize("path_i", [0, 1, 2])
def test_vehicle_reaches_the_end_of_each_path_monotonically(town, world, path_i):
    far_away = _standing([[5000.0, 5000.0]])
    carry, (progress, pos, speed) = _drive(
        world, path_i, far_away, make_rule_based_driver(), CFG, 15 * 150
    )
    assert bool(carry.car.arrived)
    progress = np.asarray(progress)
    assert np.all(np.diff(progress) >= 0.0)
    wp = town.paths[path_i].waypoints
    assert np.linalg.norm(np.asarray(carry.car.pos) - wp[-1]) < 2.0
    off_path = point_polyline_distance(np.asarray(pos), wp)
    assert off_path.max() < 2.0  # corners are cut a little, never by a lane
    assert np.asarray(speed).max() <= CFG.vehicle.speed_limit


def test_rule_driver_brakes_for_a_pedestrian_ahead(world):
    car, _, scene = _init_run(jax.random.key(0), 0, 0, 0, world)
    route = scene.route
    car = car.replace(speed=jnp.float32(8.0))
    ahead = car.pos + 15.0 * jnp.array([jnp.cos(car.yaw), jnp.sin(car.yaw)])
    far = car.pos + 30.0 * jnp.array([jnp.cos(car.yaw), jnp.sin(car.yaw)])
    drive = jax.jit(make_rule_based_driver())
    act = lambda peds: int(drive(DriverInput(car=car, route=route, peds=peds)))  # noqa: E731
    assert act(_standing([ahead])) == FULL_BRAKE  # time to collision 1.6 s
    assert act(_standing([far + jnp.array([0.0, 5.0 * 0])])) == DECELERATE  # 3.4 s
    beside = car.pos + 5.0 * jnp.array([-jnp.sin(car.yaw), jnp.cos(car.yaw)])
    assert act(_standing([beside])) != FULL_BRAKE  # not in the way
    slow_car = car.replace(speed=jnp.float32(0.0))
    assert int(drive(DriverInput(car=slow_car, route=route, peds=_standing([beside])))) == (
        ACCELERATE_2
    )


def test_collision_is_detected_and_the_rule_driver_avoids_it(world):
    car, _, _ = _init_run(jax.random.key(0), 0, 0, 0, world)
    in_the_way = _standing([car.pos + 25.0 * jnp.array([jnp.cos(car.yaw), jnp.sin(car.yaw)])])
    reckless = lambda view: jnp.int32(ACCELERATE_2)  # noqa: E731
    hit, _ = _drive(world, 0, in_the_way, reckless, CFG, 15 * 8)
    assert int(hit.collisions) == 1 and float(hit.min_gap) <= 0.0
    safe, _ = _drive(world, 0, in_the_way, make_rule_based_driver(), CFG, 15 * 8)
    assert int(safe.collisions) == 0 and float(safe.min_gap) > 0.5
    assert float(safe.car.speed) < 2.0  # creeping up behind the pedestrian, not past it


def test_route_spacing_is_arc_length_even_with_a_corner_at_the_start():
    """A route whose polyline turns 0.36 m after its start: its points are 1 m apart along
    the polyline, so its length is the polyline's 60 m (the chord of its first two points,
    0.73 m, is not the spacing)."""
    wp = np.array([[0.0, -0.36], [0.0, 0.0], [59.64, 0.0]])
    route = vehicle.build_route(wp, 64, vehicle.VehicleParams())
    np.testing.assert_allclose(float(route.length_m), 60.0, rtol=1e-6)
    np.testing.assert_allclose(float(route.spacing_m), 1.0, rtol=1e-6)
    assert int(route.n) == 61
