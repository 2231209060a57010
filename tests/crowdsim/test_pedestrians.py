import jax
import jax.numpy as jnp
import numpy as np

from crowdsim import pedestrians as P

POINTS = jnp.array([[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]]], jnp.float32)
N_POINTS = jnp.array([4], jnp.int32)


def _spawn(n=64, key=0, active=None):
    group = jnp.zeros(n, jnp.int32)
    active = jnp.ones(n, bool) if active is None else active
    return P.spawn(jax.random.key(key), group, active, POINTS, N_POINTS)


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
    step = jax.jit(lambda p: P.step(p, POINTS, N_POINTS, 1 / 15))
    first_dest = np.asarray(peds.dest)
    reached = np.zeros(32, bool)
    for _ in range(15 * 40):  # 40 s; the longest leg, a diagonal, is 14.1 m
        before = peds
        peds = step(peds)
        hit = np.asarray(peds.leg) > np.asarray(before.leg)
        # On arrival the pedestrian stands exactly on its old destination.
        assert np.allclose(np.asarray(peds.pos)[hit], np.asarray(before.dest)[hit])
        reached |= np.asarray(peds.leg) > 0
    fast = np.asarray(peds.speed) > 0.36  # covers 14.2 m in 40 s
    assert reached[fast].all()
    # Destinations are candidate points of the group.
    d = np.min(np.linalg.norm(np.asarray(peds.dest)[:, None] - np.asarray(POINTS[0]), axis=-1), 1)
    assert np.all(d == 0.0) and not np.array_equal(first_dest, np.asarray(peds.dest))


def test_walking_speed_is_the_drawn_speed():
    peds = _spawn(16)
    nxt = P.step(peds, POINTS, N_POINTS, 0.1)
    moved = np.linalg.norm(np.asarray(nxt.pos - peds.pos), axis=1)
    going = np.linalg.norm(np.asarray(peds.dest - peds.pos), axis=1) > 0.2
    np.testing.assert_allclose(moved[going], 0.1 * np.asarray(peds.speed)[going], rtol=1e-4)
    v = np.linalg.norm(np.asarray(P.velocity(peds)), axis=1)
    np.testing.assert_allclose(v[going], np.asarray(peds.speed)[going], rtol=1e-5)


def test_inactive_pedestrians_stay_put():
    active = jnp.arange(8) < 4
    peds = _spawn(8, active=active)
    nxt = P.step(peds, POINTS, N_POINTS, 1.0)
    assert np.array_equal(np.asarray(nxt.pos)[4:], np.asarray(peds.pos)[4:])
    assert np.all(np.asarray(P.velocity(peds))[4:] == 0.0)


def test_destination_hash_is_uniform():
    seeds = jnp.arange(20000, dtype=jnp.uint32)
    idx = np.asarray(P.destination_index(seeds, jnp.zeros_like(seeds), jnp.int32(7)))
    counts = np.bincount(idx, minlength=7)
    expected = 20000 / 7
    chi2 = np.sum((counts - expected) ** 2 / expected)
    assert chi2 < 22.5  # chi-square, 6 dof, p = 0.001


def _one(pos, dest, speed=1.5):
    return P.Pedestrians(
        pos=jnp.array([pos], jnp.float32),
        dest=jnp.array([dest], jnp.float32),
        speed=jnp.array([speed], jnp.float32),
        active=jnp.array([True]),
        group=jnp.array([0]),
        leg=jnp.array([0], jnp.uint32),
        seed=jnp.array([1], jnp.uint32),
        waiting=jnp.array([False]),
    )


ZONE = (2.75, 5.0, 2.5, 2.25)  # behind, ahead, half width, body half length


def test_pedestrian_waits_at_the_edge_of_the_cars_zone():
    car_pos, yaw = jnp.array([0.0, 0.0]), jnp.float32(0.0)
    old = _one([3.0, 2.55], [3.0, -8.0])  # about to step in front of the car
    moved = P.step(old, POINTS, N_POINTS, 1 / 15)
    out = P.yield_to_car(old, moved, car_pos, yaw, ZONE, 1 / 15)
    assert np.allclose(np.asarray(out.pos), np.asarray(old.pos)) and bool(out.waiting[0])
    assert np.all(np.asarray(P.velocity(out)) == 0.0)


def test_pedestrian_inside_the_zone_steps_out_sideways():
    car_pos, yaw = jnp.array([0.0, 0.0]), jnp.float32(np.pi / 2)  # car heading +y
    old = _one([0.5, 0.0], [-0.5, 0.0])  # beside the body on the right, walking into it
    moved = P.step(old, POINTS, N_POINTS, 1 / 15)
    out = P.yield_to_car(old, moved, car_pos, yaw, ZONE, 1 / 15)
    # The car's right is +x here: the pedestrian moves further right by speed * dt.
    np.testing.assert_allclose(np.asarray(out.pos[0]), [0.5 + 1.5 / 15, 0.0], atol=1e-6)
