import functools
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import crowdsim
from crowdsim import pedestrians as P
from crowdsim.vehicle import Vehicle, VehicleParams
from crowdsim.world import EMPTY_ROAD, rectangle_road

VP = VehicleParams()
DT = 1 / 15
POINTS = jnp.array([[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]]], jnp.float32)
N_POINTS = jnp.array([4], jnp.int32)
# The carriageways of each group (one group here): none, or one along x through the origin,
# 7 m wide (two 3.5 m lanes).
NO_ROADS = jnp.asarray([[EMPTY_ROAD]])
ROAD = jnp.asarray([[rectangle_road(-50.0, 50.0, -3.5, 3.5)]])


def _scene(roads=NO_ROADS, points=POINTS, n_points=N_POINTS):
    return types.SimpleNamespace(roads=roads, points=points, n_points=n_points,
                                 n_spawn_points=n_points)


def _car(x, y, yaw=0.0):
    return Vehicle(pos=jnp.array([x, y], jnp.float32), yaw=jnp.float32(yaw),
                   speed=jnp.float32(0.0), seg=jnp.int32(0), progress_m=jnp.float32(0.0),
                   arrived=jnp.asarray(False))


FAR = _car(1e4, 1e4)


def _stepper(walkers: P.WalkerParams | None = None, road: bool = True):
    """jit: (peds, car, frame) -> (peds, gap), one frame of walkers of group 0 of POINTS, whose
    carriageway is ROAD (or none: `road` False)."""
    return _stepper_of(walkers or P.WalkerParams(), road)


@functools.cache
def _stepper_of(walkers: P.WalkerParams, road: bool):
    scene = _scene(ROAD if road else NO_ROADS)
    return jax.jit(lambda peds, car, frame: P.step(peds, car, scene, VP, walkers, frame, DT))


# Jitted, the set-up and check helpers compile once per shape rather than once per jnp op.
@functools.partial(jax.jit, static_argnames=("n", "key"))
def _spawn(n=64, key=0, present=None):
    group = jnp.zeros(n, jnp.int32)
    present = jnp.ones(n, bool) if present is None else present
    seed = jax.random.bits(jax.random.key(key), (2,), jnp.uint32)
    return P.place(seed, jnp.arange(n, dtype=jnp.uint32), group, present,
                   jnp.zeros(n, jnp.int32), _scene())


_SCENE_FIELDS = ("roads", "points", "n_points", "n_spawn_points")


@jax.jit
def _walking(pos, dest, speed, scene: dict):
    return P.walking(pos, dest, speed, types.SimpleNamespace(**scene), seed=[1])


def _one(pos, dest, speed=1.5, roads=ROAD, scene=None):
    """One walker (seed 1) of group 0 of `scene` (default: POINTS with `roads`)."""
    scene = scene or _scene(roads)
    return _walking(np.asarray([pos], np.float32), np.asarray([dest], np.float32),
                    np.asarray([speed], np.float32), {k: getattr(scene, k) for k in _SCENE_FIELDS})


_velocity = jax.jit(P.velocity)
_destination_index = jax.jit(P.destination_index)
_on_carriageway = jax.jit(P.on_carriageway)


def test_spawn_at_candidate_points_with_speeds_in_range():
    peds = _spawn(2000)
    speed = np.asarray(peds.speed)
    assert speed.min() >= 0.2 and speed.max() <= 1.8
    assert abs(speed.mean() - 1.0) < 0.05  # uniform on [0.2, 1.8]
    pos = np.asarray(peds.pos)
    d = np.min(np.linalg.norm(pos[:, None] - np.asarray(POINTS[0])[None], axis=-1), axis=1)
    assert np.all(d == 0.0)


def test_pedestrians_reach_their_destinations_and_pick_new_ones():
    peds = _spawn(32)
    step = _stepper(road=False)
    first_dest = np.asarray(peds.dest)
    reached = np.zeros(32, bool)
    for f in range(15 * 40):  # 40 s; the longest leg, a diagonal, is 14.1 m
        before = peds
        peds, _ = step(peds, FAR, f + 1)
        hit = np.asarray(peds.leg) > np.asarray(before.leg)
        # On arrival the pedestrian stands exactly on its old destination.
        assert np.allclose(np.asarray(peds.pos)[hit], np.asarray(before.dest)[hit])
        reached |= np.asarray(peds.leg) > 0
    fast = np.asarray(peds.speed) > 0.36  # covers 14.2 m in 40 s
    assert reached[fast].all()
    d = np.min(np.linalg.norm(np.asarray(peds.dest)[:, None] - np.asarray(POINTS[0]), axis=-1), 1)
    assert np.all(d == 0.0) and not np.array_equal(first_dest, np.asarray(peds.dest))


def test_walking_speed_is_the_drawn_speed():
    peds = _spawn(16)
    nxt, _ = _stepper(road=False)(peds, FAR, 1)
    moved = np.linalg.norm(np.asarray(nxt.pos) - np.asarray(peds.pos), axis=1)
    going = np.linalg.norm(np.asarray(peds.dest) - np.asarray(peds.pos), axis=1) > 0.2
    np.testing.assert_allclose(moved[going], DT * np.asarray(peds.speed)[going], rtol=1e-4)
    v = np.linalg.norm(np.asarray(_velocity(peds)), axis=1)
    np.testing.assert_allclose(v[going], np.asarray(peds.speed)[going], rtol=1e-5)


def test_absent_pedestrians_stay_put_and_late_ones_appear_at_their_frame():
    peds = _spawn(8, present=np.arange(8) < 6)
    peds = peds.replace(appear_frame=np.array([0, 0, 0, 0, 3, 3, 0, 0], np.int32))
    peds = peds.replace(active=np.asarray(peds.present) & (peds.appear_frame <= 0))
    step = _stepper(road=False)
    for f in range(1, 4):
        nxt, gap = step(peds, FAR, f)
        assert np.array_equal(np.asarray(nxt.pos)[4:], np.asarray(peds.pos)[4:])
        assert list(np.asarray(nxt.active)) == [True] * 4 + [f >= 3] * 2 + [False] * 2
        assert np.all(np.isinf(np.asarray(gap)[~np.asarray(nxt.active)]))
        peds = nxt
    assert np.all(np.asarray(_velocity(peds))[6:] == 0.0)


def test_pedestrians_leave_at_exit_points():
    # Group of 2 spawn points and 1 exit (index 2); the walker heads to the exit, 0.05 m away.
    scene = types.SimpleNamespace(roads=NO_ROADS, points=POINTS[:, :3], n_points=jnp.array([3]),
                                  n_spawn_points=jnp.array([2]))
    peds = _one([10.0, 9.95], [10.0, 10.0], scene=scene)
    peds = peds.replace(seed=jnp.array([_seed_heading_to(2)], jnp.uint32),
                        exit_dest=jnp.array([True]))
    out, gap = jax.jit(lambda p: P.step(p, FAR, scene, VP, P.WalkerParams(), 1, DT))(peds)
    assert not bool(out.active[0]) and not bool(out.present[0]) and np.isinf(float(gap[0]))


def _seed_heading_to(index, n=3):
    """A destination-hash seed whose first destination is `index` of n points."""
    for s in range(1000):
        if int(_destination_index(np.uint32(s), np.uint32(0), np.int32(n))) == index:
            return s
    raise AssertionError


def test_destination_hash_is_uniform():
    seeds = np.arange(20000, dtype=np.uint32)
    idx = np.asarray(_destination_index(seeds, np.zeros_like(seeds), np.int32(7)))
    counts = np.bincount(idx, minlength=7)
    expected = 20000 / 7
    chi2 = np.sum((counts - expected) ** 2 / expected)
    assert chi2 < 22.5  # chi-square, 6 dof, p = 0.001


def test_on_carriageway_of_rectangles_and_segments():
    from crowdsim.world import segment_road

    roads = np.asarray([rectangle_road(-5.0, 5.0, -1.0, 1.0),
                        segment_road([20.0, 0.0], [20.0, 10.0], 2.0)])
    pts = np.array([[0.0, 0.0], [5.0, 1.0], [5.1, 0.0], [20.0, -1.9], [21.9, 12.0],
                    [22.1, 5.0], [20.0, 12.1]], np.float32)
    assert list(np.asarray(_on_carriageway(pts, roads))) == [
        True, True, False, True, True, False, False]


def _distance_to_rectangle(point, row) -> float:
    """Metres from `point` to the rectangle `row` (0 inside), from its four corners: the
    nearest of its edges (point-to-segment, float64), an independent reading of the row."""
    c, u, hl, hw = np.asarray(row[0:2], float), np.asarray(row[2:4], float), row[4], row[5]
    n = np.array([-u[1], u[0]])
    corners = [c + sa * hl * u + sc * hw * n for sa, sc in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    p = np.asarray(point, float)
    local = np.array([np.dot(p - c, u), np.dot(p - c, n)])
    if abs(local[0]) <= hl and abs(local[1]) <= hw:
        return 0.0
    best = np.inf
    for a, b in zip(corners, corners[1:] + corners[:1]):
        t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
        best = min(best, float(np.linalg.norm(p - (a + t * (b - a)))))
    return best


@settings(max_examples=60, deadline=None)
@given(st.floats(-8, 8), st.floats(-8, 8), st.floats(0, 2 * np.pi), st.floats(0.5, 5),
       st.floats(0.5, 4), st.floats(0, 1.5),
       st.lists(st.tuples(st.floats(-12, 12), st.floats(-12, 12)), min_size=1, max_size=16))
def test_a_disc_touches_a_carriageway_when_its_centre_is_within_its_radius(
        cx, cy, angle, half_length, half_width, radius, points):
    """on_carriageway with a radius against the distance to the rectangle's outline; points
    within 1e-3 m of the radius (float32 ties) are not judged."""
    row = np.array([cx, cy, np.cos(angle), np.sin(angle), half_length, half_width], np.float32)
    pts = np.array(points, np.float32)
    got = np.asarray(_on_carriageway_r(pts, jnp.asarray(row[None]), radius))
    dist = np.array([_distance_to_rectangle(p, row.astype(float)) for p in pts])
    clear = np.abs(dist - radius) > 1e-3
    np.testing.assert_array_equal(got[clear], (dist <= radius)[clear])
    # the padding row holds nothing, whatever the radius
    assert not np.asarray(_on_carriageway_r(pts, jnp.asarray(EMPTY_ROAD[None]), radius)).any()


_on_carriageway_r = jax.jit(P.on_carriageway, static_argnums=2)


def test_a_walker_waits_with_its_whole_body_off_the_carriageway():
    """Walkers walking straight at the kerb from any angle, the car standing within the check
    distance: each one stops with its disc (RADIUS_M) off the carriageway, so a car body that
    keeps to the carriageway cannot touch it."""
    n = 64
    angle = np.linspace(0.15, np.pi - 0.15, n)  # headings across the kerb y = -3.5, northwards
    start = np.stack([np.linspace(-20, 20, n), np.full(n, -6.0)], axis=1).astype(np.float32)
    dest = (start + 20.0 * np.stack([np.cos(angle), np.sin(angle)], axis=1)).astype(np.float32)
    peds = P.walking(start, dest, 1.8, _scene(ROAD), seed=np.arange(n))
    step = _stepper()
    car = _car(0.0, 1.75)  # standing in the far lane: those whose edge is within 6 m stop
    held = np.zeros(n, bool)
    for f in range(1, 60):
        peds, _ = step(peds, car, f)
        # at the kerb (its wait counting), not kept off the car's body elsewhere
        waiting = np.asarray(peds.waiting) & (np.asarray(peds.wait_s) > 0)
        held |= waiting
        pos = np.asarray(peds.pos)
        gap = np.array([_distance_to_rectangle(p, np.asarray(ROAD[0, 0], float)) for p in pos])
        assert (gap[waiting] > P.RADIUS_M).all(), (f, gap[waiting].min())
    assert held.sum() >= n // 4  # the case is not empty: many stopped at the kerb


# A walker on the sidewalk, its edge (radius 0.3 m) 0.05 m short of the kerb (y = -3.5),
# crossing north at 1.5 m/s: its next step (0.1 m) takes its body onto the carriageway. The car
# in the far lane, its centre at y = CAR_Y (body side nearest the walker at y = 0.45): 4.3 m
# across from the walker's centre.
KERB = ([0.0, -3.85], [0.0, 10.0])
CAR_Y = 1.45


def test_walker_at_the_kerb_waits_while_the_car_is_within_the_check_distance():
    # Car heading east in the far lane, its front 3.75 m west of the walker: the walker's edge
    # is sqrt(3.75^2 + 4.3^2) - 0.3 = 5.41 m from the body (< 6 m).
    near = _car(-6.0, CAR_Y)
    peds = _one(*KERB)
    out, gap = _stepper()(peds, near, 1)
    assert np.allclose(np.asarray(out.pos), np.asarray(peds.pos)) and bool(out.waiting[0])
    np.testing.assert_allclose(float(gap[0]), np.hypot(3.75, 4.3) - 0.3, rtol=1e-6)
    assert float(out.wait_s[0]) == pytest.approx(DT)
    assert np.all(np.asarray(_velocity(out)) == 0.0)


def test_walker_at_the_kerb_walks_on_when_the_car_is_beyond_the_check_distance():
    # Front 7.75 m west: sqrt(7.75^2 + 4.3^2) - 0.3 = 8.56 m > 6 m.
    peds = _one(*KERB)
    out, _ = _stepper()(peds, _car(-10.0, CAR_Y), 1)
    np.testing.assert_allclose(np.asarray(out.pos[0]), [0.0, -3.85 + 1.5 * DT], atol=1e-6)
    assert not bool(out.waiting[0]) and float(out.wait_s[0]) == 0.0


def test_walker_gives_up_after_the_timeout_and_takes_its_next_destination():
    walkers = P.WalkerParams(timeout_s=0.5)
    step = _stepper(walkers)
    near = _car(-6.0, CAR_Y)
    peds = _one(*KERB)
    waited = []
    for f in range(1, 9):
        peds, _ = step(peds, near, f)
        waited.append(float(peds.wait_s[0]))
    # Frames of 1/15 s: it waited 7 frames (0.47 s), gave up at the 8th (0.53 s >= 0.5 s):
    # the wait is reset and it takes its next leg.
    np.testing.assert_allclose(waited[:7], DT * np.arange(1, 8), rtol=1e-5)
    assert waited[7] == 0.0 and int(peds.leg[0]) == 1
    assert max(waited) < walkers.timeout_s
    next_i = int(_destination_index(np.uint32(1), np.uint32(1), np.int32(4)))
    expected = np.asarray(POINTS[0, next_i])
    assert np.array_equal(np.asarray(peds.dest[0]), expected)


def test_walker_on_the_carriageway_keeps_walking_while_the_car_approaches():
    # Mid-road, crossing north, with the car 3 m away and closing: it does not yield.
    peds = _one([0.0, -1.0], [0.0, 10.0])
    out, _ = _stepper()(peds, _car(-5.5, -1.75), 1)
    np.testing.assert_allclose(np.asarray(out.pos[0]), [0.0, -1.0 + 1.5 * DT], atol=1e-6)
    assert not bool(out.waiting[0])


def test_a_car_driving_into_a_walker_is_a_contact():
    from crowdsim import world
    from crowdsim.rollout import SimConfig
    from crowdsim.scenarios import make_params

    params = make_params("intersection-3way")
    scene = params.scene
    # A walker standing still on the ego's lane 4 m ahead of the car's front, the car at 8 m/s.
    car = jax.jit(world.spawn)(jax.random.key(0), scene)[0].replace(speed=jnp.float32(8.0))
    ahead = np.asarray(car.pos) + np.float32([0.0, 2.25 + 4.0])
    peds = _one(ahead, ahead, speed=0.2, scene=scene)
    step = jax.jit(lambda c, p, f: world.frame_step(c, p, f, 3, scene, SimConfig()))
    gaps = []
    for f in range(15):
        car, peds, gap = step(car, peds, f)
        gaps.append(float(gap[0]))
    assert gaps[0] > 0.0 and min(gaps) <= 0.0  # the car reaches it: a contact


_body_gap = jax.jit(lambda pos, car: P.body_gap(pos, car.pos, car.yaw, VP))


@settings(max_examples=60, deadline=None)
@given(
    x=st.floats(-8.0, 8.0, allow_subnormal=False), y=st.floats(-8.0, 8.0, allow_subnormal=False),
    dx=st.floats(-12.0, 12.0, allow_subnormal=False),
    dy=st.floats(-12.0, 12.0, allow_subnormal=False),
    yaw=st.floats(-3.2, 3.2, allow_subnormal=False), speed=st.floats(0.2, 1.8),
    on_road=st.booleans(),
)
def test_nobody_walks_into_a_standing_car(x, y, dx, dy, yaw, speed, on_road):
    """Whatever its heading and speed, a walker never steps to within the body clearance of a
    standing car closer than it was, so one that starts clear never touches it."""
    car = _car(0.0, 0.0, yaw)
    peds = _one([x, y], [x + dx, y + dy], speed, roads=ROAD if on_road else NO_ROADS)
    gap0 = float(_body_gap(peds.pos, car)[0])
    if gap0 <= 0.0:
        return  # starts in contact: nothing to prove
    clearance = P.WalkerParams().body_clearance_m
    step = _stepper(road=on_road)
    before = gap0
    for f in range(1, 60):
        peds, gap = step(peds, car, f)
        after = float(gap[0])
        assert after > 0.0
        assert after >= min(before, clearance) - 1e-5
        before = after


@pytest.mark.parametrize("field,value", [
    ("check_distance_m", -1.0), ("timeout_s", 0.0), ("timeout_s", float("inf")),
    ("body_clearance_m", -0.1), ("check_distance_m", float("nan")), ("timeout_s", True),
])
def test_bad_walker_parameters_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"WalkerParams.{field}"):
        P.WalkerParams(**{field: value})


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**31 - 1),
       scenario=st.sampled_from(["intersection-3way", "intersection-4way", "town"]))
def test_a_groups_carriageways_are_all_its_pedestrians_can_reach(seed, scenario):
    """Anywhere in the hull of a group's points (where its pedestrians walk), being on one of
    the group's carriageways is being on one of the world's."""
    from crowdsim.rollout import town_roads
    from crowdsim.scenarios import LAYOUTS, layout_roads, make_params

    scene = jax.tree.map(np.asarray, make_params(scenario).scene)
    every = np.asarray(town_roads(crowdsim.load_town()) if scenario == "town"
                       else layout_roads(LAYOUTS[scenario]()), np.float32)
    rng = np.random.default_rng(seed)
    for g in range(scene.points.shape[0]):
        pts = np.asarray(scene.points[g, : int(scene.n_points[g])], np.float64)
        w = rng.dirichlet(np.full(len(pts), 0.3), size=256)  # convex combinations
        probe = np.concatenate([w @ pts, pts]).astype(np.float32)
        np.testing.assert_array_equal(np.asarray(_on_carriageway(probe, scene.roads[g])),
                                      np.asarray(_on_carriageway(probe, every)))


# The walker's defaults, pinned on either side (the kerb cases above sit at 5.41 m and 8.56 m,
# where any check distance between them passes). A car heading east in the far lane (centre
# y = CAR_Y, near side y = 0.45) seen from the kerb walker (centre y = -3.85): 4.3 m across to
# the body's side, so with its front dx metres west of the walker, the walker's edge is
# hypot(dx, 4.3) - 0.3 from the body, and a gap g needs dx = sqrt((g + 0.3)^2 - 4.3^2).
@pytest.mark.parametrize("gap, waits", [(5.95, True), (6.05, False)])
def test_the_default_check_distance_is_6_m(gap, waits):
    assert P.WalkerParams().check_distance_m == 6.0  # CARLA's HasVehicleNear(walker, 6.0)
    dx = np.sqrt((gap + 0.3) ** 2 - 4.3**2)  # 4.536 m for 5.95 m, 4.682 m for 6.05 m
    car = _car(-(dx + 0.5 * VP.length_m), CAR_Y)
    peds = _one(*KERB)
    assert float(_body_gap(peds.pos, car)[0]) == pytest.approx(gap, abs=1e-4)  # at the kerb
    out, _ = _stepper()(peds, car, 1)  # the default WalkerParams
    assert bool(out.waiting[0]) == waits
    y = float(out.pos[0, 1])
    assert y == pytest.approx(-3.85 if waits else -3.85 + 1.5 * DT, abs=1e-6)


@functools.cache
def _walk_past():
    """jit: one walker stepped, with the default WalkerParams, past a car at (x[f], y) facing
    east at frame f (a scripted car: nothing else moves it); per frame the walker's position,
    waiting flag, seconds waited and legs walked."""
    step = _stepper()

    def run(peds, car_x, car_y):
        def frame(peds, xf):
            x, f = xf
            peds, _ = step(peds, _car_at(x, car_y), f)
            return peds, (peds.pos[0], peds.waiting[0], peds.wait_s[0], peds.leg[0])

        frames = jnp.arange(1, car_x.shape[0] + 1, dtype=jnp.int32)
        return jax.lax.scan(frame, peds, (car_x, frames))[1]

    return jax.jit(run)


def _car_at(x, y):
    return Vehicle(pos=jnp.stack([x, y]).astype(jnp.float32), yaw=jnp.float32(0.0),
                   speed=jnp.float32(0.0), seg=jnp.int32(0), progress_m=jnp.float32(0.0),
                   arrived=jnp.asarray(False))


N_WAIT_FRAMES = 915  # a little over 60 s at 15 frames a second


def test_the_default_timeout_is_60_s():
    """A walker held at the kerb by a standing car gives up after 60 s of waiting (the real
    default, not an override): still waiting at 59.9 s, re-routed at 60 s."""
    assert P.WalkerParams().timeout_s == 60.0  # CARLA 0.9
    car_x = np.full(N_WAIT_FRAMES, -6.0, np.float32)  # gap 5.41 m (the case above): it waits
    pos, waiting, wait_s, leg = jax.device_get(
        _walk_past()(_one(*KERB), car_x, np.float32(CAR_Y)))
    # The wait is summed in float32, a frame (1/15 s) at a time, and compared with 60 s.
    acc, give_up = np.float32(0.0), None
    for f in range(1, N_WAIT_FRAMES + 1):
        acc = np.float32(acc + np.float32(DT))
        if acc >= np.float32(60.0):
            give_up = f
            break
    assert give_up in (900, 901)  # 60 s = 900 frames, give or take the float32 sum
    before = give_up - 1  # frames 1 .. before: waiting, on its first leg, at the kerb
    assert waiting[:before].all() and (leg[:before] == 0).all()
    np.testing.assert_allclose(wait_s[:before], DT * np.arange(1, before + 1), rtol=1e-4)
    assert 59.9 < wait_s[before - 1] < 60.0
    np.testing.assert_array_equal(pos[:before], np.tile(np.float32(KERB[0]), (before, 1)))
    # Frame give_up: it gives up (its wait is reset) and takes its next destination.
    assert leg[give_up - 1] == 1 and wait_s[give_up - 1] == 0.0


def test_walker_waits_while_the_car_passes_and_walks_on_once_it_has():
    """The kerb walker and a car in the far lane driving east at 5 m/s (1/3 m a frame), its
    centre at x = -6 + f/3 at frame f: the walker waits while the body is within 6 m and steps
    onto the carriageway at the first frame it is not.

    Front 3.75 m west at the start: within 6 m (5.41 m). Alongside (|x| <= 2.25): 4.3 - 0.3 =
    4.0 m. Past it, the rear corner is x - 2.25 east: the gap hypot(x - 2.25, 4.3) - 0.3 is
    <= 6 m up to x - 2.25 = sqrt(6.3^2 - 4.3^2) = 4.536 m, x = 6.786 m. Frame 38: x = 6.667,
    gap 5.86 m, waits; frame 39: x = 7.0, gap hypot(4.75, 4.3) - 0.3 = 6.107 m, walks."""
    f = np.arange(1, N_WAIT_FRAMES + 1)
    car_x = (-6.0 + f / 3.0).astype(np.float32)
    pos, waiting, wait_s, _ = jax.device_get(_walk_past()(_one(*KERB), car_x, np.float32(CAR_Y)))
    assert waiting[:38].all() and not waiting[38:60].any()
    np.testing.assert_allclose(wait_s[:38], DT * np.arange(1, 39), rtol=1e-5)
    assert (wait_s[38:60] == 0.0).all()
    np.testing.assert_array_equal(pos[:38], np.tile(np.float32(KERB[0]), (38, 1)))
    # From frame 39 on it walks north at 1.5 m/s: 0.1 m a frame.
    np.testing.assert_allclose(pos[38:60, 1], -3.85 + 0.1 * np.arange(1, 23), atol=1e-5)
    assert (pos[38:60, 0] == 0.0).all()


_squared_norm = jax.jit(P.squared_norm)


# Components whose squares are normal floats (XLA's CPU backend flushes subnormals to zero).
_COMPONENT = st.floats(-1e6, 1e6, width=32).filter(lambda x: x == 0.0 or abs(x) > 1e-15)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(_COMPONENT, _COMPONENT), min_size=1, max_size=40))
def test_squared_norm_is_the_sum_of_squares_rounded_as_numpy_rounds_it(vectors):
    """Written out, x * x + y * y rounds exactly as the sum over the last axis (NumPy, float32):
    each square rounded, then their sum; never a fused multiply-add."""
    v = np.asarray(vectors, np.float32)
    want = np.sum(v * v, axis=-1, dtype=np.float32)
    np.testing.assert_array_equal(np.asarray(_squared_norm(v)), want)


def test_the_kept_kerb_flag_is_the_kerb_test_of_the_position_at_every_frame():
    """``on_road`` travels with the position: after every frame of a 3-way episode it equals
    the kerb test of where each walker stands, and walkers do step on and off the road."""
    env, params = crowdsim.make("intersection-3way")
    _, state = env.reset_env(jax.random.key(7), params)

    def body(s, k):
        _, s2, *_ = env.step_env(k, s, jnp.int32(1), params)
        fresh = P.touches_road(s2.peds.pos, s2.peds.group, params.scene)
        return s2, (s2.peds.on_road, fresh, s2.peds.active)

    _, (kept, fresh, active) = jax.jit(lambda s, ks: jax.lax.scan(body, s, ks))(
        state, jax.random.split(jax.random.key(8), 300))
    kept, fresh, active = map(np.asarray, (kept, fresh, active))
    np.testing.assert_array_equal(kept, fresh)
    changed = (kept[1:] != kept[:-1]) & active[1:]
    assert changed.sum() >= 2 and kept[active].any() and (~kept[active]).any()


def test_relocated_walkers_carry_their_kerb_flag():
    scene = _scene(ROAD)
    peds = P.walking([[0.0, 20.0], [0.0, 20.0]], [[0.0, 20.0], [0.0, 20.0]], 1.0, scene)
    assert not np.asarray(peds.on_road).any()
    moved = P.relocated(peds, [[0.0, 20.0], [0.0, 3.6]], scene)  # 3.6 m: the disc overhangs
    np.testing.assert_array_equal(np.asarray(moved.on_road), [False, True])
    np.testing.assert_array_equal(np.asarray(moved.pos), np.float32([[0.0, 20.0], [0.0, 3.6]]))
    one = P.touches_road(jnp.array([0.0, 3.6]), jnp.int32(0), scene)  # one walker: bool[]
    assert one.shape == () and bool(one)
