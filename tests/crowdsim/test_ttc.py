"""Time to collision: hand-computed scenes, a float64 reference, the engine's near-miss seconds."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, event, given, settings
from hypothesis import strategies as st

import crowdsim
from crowdsim import numpy_baseline, rollout
from crowdsim import pedestrians as ped_lib
from crowdsim.ttc import car_drives_into, front_conflicts, near_miss, time_to_collision
from crowdsim.vehicle import Vehicle

L, W, R = 4.5, 2.0, ped_lib.RADIUS_M  # the default car and a pedestrian's disc
HL, HW = L / 2, W / 2


@jax.jit
def _ttc(car_pos, car_yaw, car_vel, ped_pos, ped_vel):
    return time_to_collision(car_pos, car_yaw, car_vel, L, W, ped_pos, ped_vel, R)


def ttc(ped_pos, ped_vel, car_speed=0.0, car_pos=(0.0, 0.0), car_yaw=0.0):
    """f64[P]: TTC of walkers f[P, 2] around a car driving `car_speed` m/s along `car_yaw`."""
    car_vel = car_speed * np.array([math.cos(car_yaw), math.sin(car_yaw)])
    f32 = lambda x: jnp.asarray(np.asarray(x, np.float64), jnp.float32)  # noqa: E731
    out = _ttc(f32(car_pos), f32(car_yaw), f32(car_vel), f32(np.atleast_2d(ped_pos)),
               f32(np.atleast_2d(ped_vel)))
    return np.asarray(out, np.float64)


def test_head_on():
    # Walker 10 m ahead of the front bumper (its centre), walking at 1.5 m/s toward a car
    # driving at 5 m/s: the gap from its edge, 10 - 0.3 m, closes at 6.5 m/s.
    got = ttc([HL + 10.0, 0.0], [-1.5, 0.0], car_speed=5.0)
    assert got[0] == pytest.approx((10.0 - 0.3) / 6.5, abs=1e-5)  # 1.4923 s: a near miss
    # Standing there instead: 9.7 m at 5 m/s, 1.94 s.
    assert ttc([HL + 10.0, 0.0], [0.0, 0.0], car_speed=5.0)[0] == pytest.approx(1.94, abs=1e-5)
    # The same scene turned by 60 degrees and moved: the same TTC.
    yaw = math.pi / 3
    u = np.array([math.cos(yaw), math.sin(yaw)])
    moved = ttc(np.array([30.0, -7.0]) + (HL + 10.0) * u, -1.5 * u, car_speed=5.0,
                car_pos=(30.0, -7.0), car_yaw=yaw)
    assert moved[0] == pytest.approx((10.0 - 0.3) / 6.5, abs=1e-4)


def test_crossing_ahead():
    # Car at 10 m/s; a walker 2.2 m right of the centre line and 20.3 m ahead of the front
    # bumper crosses at 1.2 m/s. Relative to the car it moves (-10, 1.2) m/s: it reaches the
    # front face widened by its radius (x = 2.25 + 0.3) at t = 20 / 10 = 2 s, by when it is at
    # y = -2.2 + 2.4 = 0.2, inside the car's width: it steps into the car's lane, TTC 2 s.
    got = ttc([HL + 0.3 + 20.0, -2.2], [0.0, 1.2], car_speed=10.0)
    assert got[0] == pytest.approx(2.0, abs=1e-5)
    # From 0.6 m farther right it is at y = -0.4 at t = 2 s: still 2 s. From 2.2 m farther
    # right it is at y = -2 then, and reaches y = -1.3 (the widened side, the corner circles'
    # reach) only at t = (4.4 - 1.3) / 1.2 = 2.58 s, when x = 22.55 - 25.8 < -2.55: behind the
    # car. Never.
    got = ttc([[HL + 0.3 + 20.0, -2.8], [HL + 0.3 + 20.0, -4.4]], [[0.0, 1.2], [0.0, 1.2]],
              car_speed=10.0)
    assert got[0] == pytest.approx(2.0, abs=1e-5) and got[1] == math.inf


def test_diverging_is_never():
    # The car drives away from a walker standing behind it, and from one walking away ahead
    # of it faster than it drives; one beside it walks away sideways; and a stopped car with
    # a walker walking away from it.
    got = ttc([[-6.0, 0.0], [8.0, 0.0], [0.0, 3.0]], [[0.0, 0.0], [1.8, 0.0], [0.0, 1.0]],
              car_speed=1.0)
    assert got.tolist() == [math.inf, math.inf, math.inf]
    assert ttc([0.0, 3.0], [0.0, 1.0])[0] == math.inf


def test_standing_beside_a_moving_car_is_never():
    # A walker waiting at the kerb 0.45 m from the side of a car in its lane (centre at
    # y = 1 + 0.3 + 0.45): beside the car and 10 m ahead of it, the car drives past at 8 m/s.
    side = HW + R + 0.45
    got = ttc([[0.0, side], [10.0, side], [10.0, -side]], np.zeros((3, 2)), car_speed=8.0)
    assert got.tolist() == [math.inf, math.inf, math.inf]


def test_standing_ahead_of_a_stopped_car_is_never():
    got = ttc([[HL + 0.5, 0.0], [5.0, 0.5]], np.zeros((2, 2)), car_speed=0.0)
    assert got.tolist() == [math.inf, math.inf]
    # ... but the moment the car moves at 2 m/s, the first is 0.2 m from touching: 0.1 s.
    assert ttc([HL + 0.5, 0.0], [0.0, 0.0], car_speed=2.0)[0] == pytest.approx(0.1, abs=1e-5)


def test_rounded_corner():
    # A stopped car; a walker 0.15 m outside the line of the left side walks at 2 m/s toward
    # the rear from 10 m ahead of the centre. It first touches the front-left corner's circle
    # (radius 0.3 about (2.25, 1)) where (x - 2.25)^2 + 0.15^2 = 0.3^2: x = 2.25 + sqrt(0.0675),
    # at t = (10 - 2.25 - sqrt(0.0675)) / 2 = 3.7451 s: later than the square box of half
    # extents (2.55, 1.3) would say (3.725 s), earlier than the side (x = 2.25: 3.875 s).
    got = ttc([10.0, HW + 0.15], [-2.0, 0.0])
    assert got[0] == pytest.approx((10.0 - HL - math.sqrt(0.0675)) / 2.0, abs=1e-5)
    # Straight at the corner along the diagonal (3, 4) m away from it at 1 m/s: 5 - 0.3 m.
    got = ttc([HL + 3.0, HW + 4.0], [-0.6, -0.8])
    assert got[0] == pytest.approx(4.7, abs=1e-5)


def test_touching_is_zero_and_not_a_near_miss():
    pos = np.array([[HL + 0.15, 0.0], [HL + 1.0, 0.0], [HL + 1.0, 0.0], [0.0, HW + 0.2]])
    vel = np.array([[-1.0, 0.0], [-1.0, 0.0], [-1.0, 0.0], [0.0, 0.0]])
    got = ttc(pos, vel, car_speed=0.0)
    np.testing.assert_allclose(got, [0.0, 0.7, 0.7, 0.0], atol=1e-5)
    active = jnp.array([True, True, False, True])
    got = jnp.asarray(got, jnp.float32)
    driven = jnp.ones(4, bool)  # as if the car drove into every one of them
    assert bool(near_miss(got, driven, active, 1.5))  # the second walker
    assert not bool(near_miss(got, driven, active, 0.5))  # 0.7 s: not < 0.5
    # Touching only (the first and last): a contact, not a near miss.
    assert not bool(near_miss(got, driven, active & (got == 0.0), 1.5))
    # The second walker, not driven into: no near miss.
    assert not bool(near_miss(got, driven & (jnp.arange(4) != 1), active, 1.5))


@jax.jit
def _driven_into(car_pos, car_yaw, car_vel, ped_pos, ped_vel):
    t = time_to_collision(car_pos, car_yaw, car_vel, L, W, ped_pos, ped_vel, R)
    hit = car_drives_into(car_pos, car_yaw, car_vel, L, ped_pos, ped_vel, t)
    t1, hit1 = front_conflicts(car_pos, car_yaw, car_vel, L, W, ped_pos, ped_vel, R)
    # the engine's one-pass form is the two functions, exactly (NaN-free: equal is equal)
    return jnp.where(jnp.all(t1 == t) & jnp.all(hit1 == hit), t, jnp.nan), hit


def driven_into(ped_pos, ped_vel, car_speed=0.0, car_yaw=0.0):
    """(TTC f64[P], the car drives into it bool[P]) of walkers around a car at the origin."""
    car_vel = car_speed * np.array([math.cos(car_yaw), math.sin(car_yaw)])
    f32 = lambda x: jnp.asarray(np.asarray(x, np.float64), jnp.float32)  # noqa: E731
    t, hit = _driven_into(f32([0.0, 0.0]), f32(car_yaw), f32(car_vel),
                          f32(np.atleast_2d(ped_pos)), f32(np.atleast_2d(ped_vel)))
    return np.asarray(t, np.float64), np.asarray(hit)


def test_only_touches_the_car_drives_into_count():
    """The walker model never walks into a vehicle's body: a walker walking at a standing car
    or into the side of a passing one has a finite TTC but cannot collide; a walker the car's
    front would reach can."""
    # Walking at a standing car's front, 2 m away at 1.4 m/s: TTC (2 - 0.3) / 1.4 = 1.214 s,
    # but the car does not move: not driven into.
    t, hit = driven_into([[HL + 2.0, 0.0]], [[-1.4, 0.0]], car_speed=0.0)
    assert t[0] == pytest.approx(1.7 / 1.4, abs=1e-5) and not hit[0]
    # The same walker, the car at 3 m/s: (2 - 0.3) / 4.4 = 0.386 s, at its front bumper.
    t, hit = driven_into([[HL + 2.0, 0.0]], [[-1.4, 0.0]], car_speed=3.0)
    assert t[0] == pytest.approx(1.7 / 4.4, abs=1e-5) and hit[0]
    # Walking into the side of a car passing at 5 m/s, from 1 m beside it at 1.4 m/s: it
    # touches the side after (1 - 0.3) / 1.4 = 0.5 s, when the car has moved 2.5 m, at
    # x = 1 - 2.5 = -1.5 m of the car (|x| <= 2.25 m: the side): not driven into.
    t, hit = driven_into([[1.0, HW + 1.0]], [[0.0, -1.4]], car_speed=5.0)
    assert t[0] == pytest.approx(0.7 / 1.4, abs=1e-5) and not hit[0]
    # Crossing 3 m ahead of the bumper, 1.5 m to the side, at 1.5 m/s, the car at 6 m/s:
    # enters the front slab |y| <= HW when y = 1.0, at t = 1/3 s; the bumper plane is then
    # 3 - 2 = 1 m ahead: not yet. It touches the front face (x = HL + R) when
    # 3 - 6 t = 0.3, t = 0.45 s, at y = 1.5 - 0.675 = 0.825 (inside the face): driven into.
    t, hit = driven_into([[HL + 3.0, 1.5]], [[0.0, -1.5]], car_speed=6.0)
    assert t[0] == pytest.approx(0.45, abs=1e-5) and hit[0]
    # Catching up from behind with a car at 1 m/s, walker at 1.5 m/s: touches the back.
    t, hit = driven_into([[-HL - 1.0, 0.0]], [[1.5, 0.0]], car_speed=1.0)
    assert t[0] == pytest.approx(0.7 / 0.5, abs=1e-5) and not hit[0]
    # Never touching: never driven into.
    t, hit = driven_into([[HL + 5.0, 5.0]], [[0.0, 1.0]], car_speed=5.0)
    assert math.isinf(t[0]) and not hit[0]
    # Rotation and translation change nothing (the front is the heading's side).
    t, hit = driven_into([[0.0, HL + 2.0]], [[0.0, -1.4]], car_speed=3.0, car_yaw=math.pi / 2)
    assert t[0] == pytest.approx(1.7 / 4.4, abs=1e-5) and hit[0]


def _distance(q, hl, hw):
    """f64[...]: distance from points q f64[..., 2] to the box of half extents (hl, hw)."""
    dx = np.maximum(np.abs(q[..., 0]) - hl, 0.0)
    dy = np.maximum(np.abs(q[..., 1]) - hw, 0.0)
    return np.hypot(dx, dy)


def _reference_ttc(p, v, horizon_s=200.0):
    """(first time the distance from p + t v to the box reaches R, least distance over
    [0, horizon_s]), in float64 by golden-section search and bisection: the distance to a
    convex box along a line is convex in t."""
    d = lambda t: float(_distance(p + t * v, HL, HW))  # noqa: E731
    lo, hi = 0.0, horizon_s
    g = (math.sqrt(5.0) - 1.0) / 2.0
    for _ in range(200):
        a, b = hi - g * (hi - lo), lo + g * (hi - lo)
        if d(a) < d(b):
            hi = b
        else:
            lo = a
    t_min = 0.5 * (lo + hi)
    d_min = d(t_min)
    if d_min > R:
        return math.inf, d_min
    lo, hi = 0.0, t_min
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if d(mid) > R else (lo, mid)
    return hi, d_min


@settings(max_examples=150, deadline=None)
@given(
    st.floats(-np.pi, np.pi), st.floats(0.0, 12.0),  # car yaw, speed
    st.floats(-12.0, 12.0), st.floats(-8.0, 8.0),  # walker in the car's frame
    st.floats(-6.0, 6.0), st.floats(-4.0, 4.0),  # the point (car frame) it moves toward
    st.floats(0.2, 14.0),  # relative speed, m/s
    st.floats(-200.0, 200.0), st.floats(-200.0, 200.0),  # where the car is
)
def test_ttc_is_the_first_touch_of_the_extrapolated_motion(yaw, speed, lx, ly, ax, ay, rel,
                                                            cx, cy):
    """Against an independent float64 search along the extrapolated relative motion: the TTC
    is the first time the walker's centre comes within R of the box, inf if it never does
    (the scene drawn in the car's frame, then turned by its yaw and moved to its place)."""
    p, aim = np.array([lx, ly]), np.array([ax, ay])
    assume(_distance(p, HL, HW) > R + 1e-2)  # touching or all but: the hand cases cover it
    assume(np.linalg.norm(aim - p) > 1e-3)
    v = rel * (aim - p) / np.linalg.norm(aim - p)  # relative velocity in the car's frame
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s], [s, c]])  # car frame -> world
    car_vel = speed * np.array([c, s])
    ped_vel = car_vel + rot @ v
    world = np.array([cx, cy]) + rot @ p
    got = ttc(world, ped_vel, car_speed=speed, car_pos=(cx, cy), car_yaw=yaw)[0]
    want, d_min = _reference_ttc(p, v)
    assume(abs(d_min - R) >= 1e-2)  # grazing: float32 may fairly say either
    event("never touches" if want == math.inf else "touches")
    if want == math.inf:
        assert got == math.inf or got > 150.0, (got, d_min)
    else:
        assert got == pytest.approx(want, rel=1e-3, abs=2e-3), (got, want, d_min)
        assert float(_distance(p + got * v, HL, HW)) == pytest.approx(R, abs=5e-3)


def test_numpy_twin_agrees_on_random_scenes():
    rng = np.random.default_rng(7)
    n = 2000
    car_pos = rng.uniform(-50, 50, 2).astype(np.float32)
    for yaw, speed in [(0.3, 6.0), (-2.0, 0.0), (2.9, 11.0)]:
        ped_pos = (car_pos + rng.uniform(-15, 15, (n, 2))).astype(np.float32)
        ped_vel = rng.uniform(-1.8, 1.8, (n, 2)).astype(np.float32)
        ped_vel[: n // 4] = 0.0  # standing walkers
        car_vel = (speed * np.array([np.cos(yaw), np.sin(yaw)])).astype(np.float32)
        want = numpy_baseline.time_to_collision(car_pos, np.float32(yaw), car_vel, L, W,
                                                ped_pos, ped_vel, R)
        got = np.asarray(_ttc(car_pos, np.float32(yaw), car_vel, ped_pos, ped_vel))
        assert np.array_equal(np.isinf(got), np.isinf(want))
        np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)],
                                   rtol=1e-4, atol=1e-4)
        assert np.isfinite(got).sum() > 100 and (got == 0).sum() > 0


class _Scene:  # what pedestrians.walking needs of a scene: one group, no roads
    n_points = jnp.array([1], jnp.int32)
    n_spawn_points = jnp.array([1], jnp.int32)
    roads = jnp.zeros((1, 1, 6), jnp.float32)


def test_a_near_miss_second_uses_the_walkers_own_motion():
    """The engine's sample: the car at its speed along its yaw, walkers toward their
    destinations at their speed, standing while they wait, the inactive ignored."""
    car = Vehicle(pos=jnp.array([0.0, 0.0]), yaw=jnp.float32(0.0), speed=jnp.float32(5.0),
                  seg=jnp.int32(0), progress_m=jnp.float32(0.0), arrived=jnp.bool_(False))
    cfg = rollout.SimConfig()
    second = jax.jit(rollout.near_miss_second, static_argnums=2)

    def peds(pos, dest, waiting=False, active=True):
        p = ped_lib.walking(jnp.array([pos]), jnp.array([dest]), 1.0, _Scene,
                            active=jnp.array([active]))
        return p.replace(waiting=jnp.array([waiting]))

    # 5 m ahead of the bumper, standing: (5 - 0.3) / 5 = 0.94 s.
    assert bool(second(car, peds([HL + 5.0, 0.0], [HL + 5.0, 0.0]), cfg))
    # 9 m ahead, walking away at 1 m/s: (9 - 0.3) / 4 = 2.2 s; waiting there: 1.74 s.
    assert not bool(second(car, peds([HL + 9.0, 0.0], [50.0, 0.0]), cfg))
    assert not bool(second(car, peds([HL + 9.0, 0.0], [50.0, 0.0], waiting=True), cfg))
    # 7 m ahead walking toward the car: (7 - 0.3) / 6 = 1.12 s; waiting at the kerb: 1.34 s.
    assert bool(second(car, peds([HL + 7.0, 0.0], [-50.0, 0.0]), cfg))
    assert bool(second(car, peds([HL + 7.0, 0.0], [-50.0, 0.0], waiting=True), cfg))
    # ... not in the scene; or with a threshold of 1 s.
    assert not bool(second(car, peds([HL + 7.0, 0.0], [-50.0, 0.0], active=False), cfg))
    strict = dataclasses.replace(cfg, near_miss_ttc_s=1.0)
    assert not bool(second(car, peds([HL + 7.0, 0.0], [-50.0, 0.0]), strict))
    # Walking at a standing car's bumper from 1 m: TTC 0.5 s, but the car does not move.
    stopped = car.replace(speed=jnp.float32(0.0))
    assert not bool(second(stopped, peds([HL + 1.0, 0.0], [-50.0, 0.0]), cfg))
    # Beside the car at the kerb, 0.45 m from its side: never.
    assert not bool(second(car, peds([1.0, HW + R + 0.45], [1.0, 20.0], waiting=True), cfg))


def test_the_threshold_is_validated():
    for bad in (0.0, -1.0, math.inf, math.nan, True, "1.5"):
        with pytest.raises(ValueError, match="SimConfig.near_miss_ttc_s"):
            rollout.SimConfig(near_miss_ttc_s=bad)


@pytest.fixture(scope="module")
def town():
    return crowdsim.load_town()


def test_near_miss_seconds_leave_every_other_output_alone(town):
    """Counting with another threshold changes near_miss_s only (the sample feeds nothing
    back); a larger threshold counts at least as many seconds, none beyond the valid ones;
    batched runs equal runs simulated one at a time."""
    grid = crowdsim.traversal_grid(town, paths=["C"], days=["Sat"], times=["19:00"])
    key = jax.random.key(5)
    base = crowdsim.simulate_traversals(key, town, grid, 3, chunk_size=32)
    wide_cfg = rollout.SimConfig(near_miss_ttc_s=3.0)
    wide = crowdsim.simulate_traversals(key, town, grid, 3, chunk_size=32, config=wide_cfg)
    for f in ("near_counts", "valid", "collisions", "duration_s", "stalled", "min_gap_m",
              "max_speed", "n_pedestrians"):
        assert np.array_equal(getattr(base, f), getattr(wide, f)), f
    assert base.near_miss_s.dtype == np.int32 and base.near_miss_s.shape == (1, 3)
    assert base.near_miss_ttc_s == 1.5 and wide.near_miss_ttc_s == 3.0
    assert np.all(wide.near_miss_s >= base.near_miss_s) and wide.near_miss_s.sum() > 0
    assert np.all(wide.near_miss_s <= base.valid.sum(-1))
    config = rollout.SimConfig()
    world = rollout.build_world(town, crowdsim.load_demand(), config)
    p, d, t = (int(x[0]) for x in (grid.path_idx, grid.day_idx, grid.time_idx))
    one = jax.jit(lambda k: rollout.simulate_one(
        k, p, d, t, world, driver=crowdsim.make_rule_based_driver(), config=config,
        n_seconds=rollout.horizon_seconds(town, config), n_slots=288))
    for r in range(3):
        out = one(rollout.run_keys(key, np.array([0]), np.array([r]))[0])
        assert int(out["near_miss_s"]) == base.near_miss_s[0, r]


def test_numpy_baseline_counts_the_same_near_miss_seconds(town):
    """Same initial state, same model: the NumPy loop's near-miss seconds are the engine's."""
    config = rollout.SimConfig()
    world = rollout.build_world(town, crowdsim.load_demand(), config)
    n_seconds = 60
    key = rollout.run_keys(jax.random.key(3), np.array([0]), np.array([0]))[0]
    car, peds, scene = jax.jit(rollout.init_run, static_argnums=(1, 2, 3))(key, 0, 0, 5, world)
    n_slots = rollout.slot_bucket(int(np.asarray(peds.active).sum()))
    jax_out = jax.jit(lambda k: rollout.simulate_one(
        k, 0, 0, 5, world, driver=crowdsim.make_rule_based_driver(), config=config,
        n_seconds=n_seconds, n_slots=n_slots))(key)
    np_route = {k: np.asarray(v) for k, v in dataclasses.asdict(scene.route).items()}
    np_out = numpy_baseline.run_traversal(
        numpy_baseline.run_from(car, peds), np_route, np.asarray(world.points),
        np.asarray(world.n_points), np.asarray(world.roads), config, n_seconds)
    assert np.array_equal(np_out["valid"], np.asarray(jax_out["valid"]))
    assert np_out["near_miss_s"] == int(jax_out["near_miss_s"]) > 0
