"""Scenarios as env params: geometry, waypoints, crowds, the town traversal, bad names."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import crowdsim
from crowdsim import scenarios as S
from crowdsim.demand import DemandError
from crowdsim.pedestrians import WalkerParams
from crowdsim.town import TownError
from crowdsim.world import DEMAND, UNIFORM


@pytest.fixture(scope="module")
def three():
    return S.make_params("intersection-3way")


@pytest.fixture(scope="module")
def four():
    return S.make_params("intersection-4way")


def test_unknown_scenario_is_one_clear_error():
    with pytest.raises(ValueError, match=r"scenario: unknown scenario 'roundabout'"):
        S.make_params("roundabout")
    with pytest.raises(ValueError, match=r"scenario: unknown scenario 'roundabout'"):
        crowdsim.IntersectionEnv("roundabout")
    with pytest.raises(ValueError, match=r"scenario: unknown scenario"):
        crowdsim.make("intersection-5way")


def test_bad_crowd_settings_name_the_field():
    with pytest.raises(ValueError, match="initial_range"):
        S.make_params("intersection-3way", initial_range=(30, 5))
    with pytest.raises(ValueError, match="episode_s"):
        S.make_params("intersection-3way", episode_s=0.0)


def test_intersection_sizes_of_the_paper():
    x0, x1, y0, y1 = S.layout_3way().area
    assert (x1 - x0, y1 - y0) == (25.0, 25.0)
    x0, x1, y0, y1 = S.layout_4way().area
    assert (x1 - x0, y1 - y0) == (26.0, 17.0)


@pytest.mark.parametrize("layout", [S.layout_3way, S.layout_4way])
def test_ego_path_is_a_left_turn_through_100_waypoints(layout):
    wp = layout().waypoints
    assert wp.shape == (100, 2)
    np.testing.assert_allclose(wp[0], [1.75, -50.0])
    np.testing.assert_allclose(wp[-1], [-50.0, 1.75])
    step = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    # 46.5 m + a quarter circle of 5.25 m (8.247 m) + 46.5 m = 101.25 m, in 99 equal steps;
    # the ~8 chords across the arc are shorter than it by about s * (s/R)^2 / 24 each, 0.013 m.
    assert step.sum() == pytest.approx(93.0 + 0.5 * math.pi * 5.25, abs=0.03)
    assert step.max() - step.min() < 0.01
    heading = np.arctan2(*np.diff(wp, axis=0)[:, ::-1].T)
    assert heading[0] == pytest.approx(math.pi / 2)  # north up the stem
    assert abs(heading[-1]) == pytest.approx(math.pi)  # west along the through road
    turn = np.diff(np.unwrap(heading))
    assert np.all(turn >= -1e-9) and np.sum(turn) == pytest.approx(math.pi / 2)  # left only


def _segments_cross(p, q, path):
    """Whether segment p-q crosses the polyline `path` (proper intersection)."""
    a, b = path[:-1], path[1:]

    def orient(u, v, w):
        return np.sign((v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1])
                       - (v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0]))

    return bool(np.any((orient(p, q, a) != orient(p, q, b)) & (orient(a, b, p) != orient(a, b, q))))


@pytest.mark.parametrize("layout", [S.layout_3way, S.layout_4way])
def test_pedestrians_spawn_on_sidewalks_and_many_legs_cross_the_ego_path(layout):
    lay = layout()
    x0, x1, y0, y1 = lay.area
    crossing, legs = 0, 0
    for name, spawn, exits in lay.spawn_areas:
        pts = np.concatenate([spawn, exits])
        # inside the area, never on the carriageway
        assert np.all((pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0)
                      & (pts[:, 1] <= y1)), name
        for rx0, rx1, ry0, ry1 in lay.roads:
            on_road = (pts[:, 0] > rx0) & (pts[:, 0] < rx1) & (pts[:, 1] > ry0) & (pts[:, 1] < ry1)
            assert not on_road.any(), name
        # exits lie on the edge of the area
        on_edge = np.isclose(exits[:, 0], x0) | np.isclose(exits[:, 0], x1) | np.isclose(
            exits[:, 1], y0) | np.isclose(exits[:, 1], y1)
        assert on_edge.all(), name
        # legs start at spawn points and end at any point of the group
        cross = [_segments_cross(p, q, lay.waypoints) for p in spawn for q in pts]
        if name in ("south crossing", "west crossing"):  # the crosswalks on the ego's path
            assert np.mean(cross) >= 0.5, name
        if name == "diagonal":
            assert np.mean(cross) > 0.4
        crossing, legs = crossing + sum(cross), legs + len(cross)
    assert crossing / legs > 0.25  # 0.30 (4-way, with two crosswalks off the path), 0.37 (3-way)


def test_three_way_params(three):
    p = three
    assert p.n_slots == 50  # 30 at most at the start, 5 more at 10, 20, 30, 40 s
    arrival = np.asarray(p.scene.slot_arrival_step)
    np.testing.assert_array_equal(arrival[:30], 0)
    np.testing.assert_array_equal(arrival[30:], np.repeat([150, 300, 450, 600], 5))
    assert int(p.max_steps_in_episode) == 45 * 15 and p.dt == pytest.approx(1 / 15)
    assert p.sim.vehicle.speed_limit == 10.0 and p.sim.walkers == WalkerParams()
    assert (int(p.scene.n_initial_min), int(p.scene.n_initial_max)) == (5, 30)
    assert p.waypoints.shape == (100, 2)
    assert float(p.route.length_m) == pytest.approx(101.25, abs=0.1)
    assert p.scene.points.shape[0] == 4 and int(p.scene.spawn_mode) == UNIFORM


def test_four_way_differs_in_topology(three, four):
    assert four.scene.points.shape[0] == 5  # four crosswalks and the diagonals
    assert len(S.layout_4way().crosswalks) == 4 and len(S.layout_3way().crosswalks) == 3
    assert four.n_slots == three.n_slots


def _resets(params, n):
    env = crowdsim.IntersectionEnv()
    keys = jax.random.split(jax.random.key(42), n)
    return jax.jit(jax.vmap(lambda k: env.reset(k, params)[1]))(keys)


def test_initial_crowd_is_uniform_5_to_30_on_spawn_points(three):
    st = _resets(three, 2600)
    n0 = np.asarray(st.peds.active.sum(-1))
    assert n0.min() == 5 and n0.max() == 30
    counts = np.bincount(n0 - 5, minlength=26)
    assert counts.size == 26 and counts.min() > 50  # 100 expected per value
    assert abs(n0.mean() - 17.5) < 0.4
    # late slots are present (they appear later) but not yet active
    act = np.asarray(st.peds.active)
    assert not act[:, 30:].any() and np.asarray(st.peds.present)[:, 30:].all()
    speed = np.asarray(st.peds.speed)[act]
    assert speed.min() >= 0.2 and speed.max() <= 1.8 and abs(speed.mean() - 1.0) < 0.03
    group = np.asarray(st.peds.group)
    np.testing.assert_allclose(np.bincount(group.ravel(), minlength=4) / group.size, 0.25,
                               atol=0.01)
    # every pedestrian stands on a spawn point of its group, not on an exit
    pts, n_spawn = np.asarray(three.scene.points), np.asarray(three.scene.n_spawn_points)
    pos = np.asarray(st.peds.pos)
    d = np.linalg.norm(pos[:, :, None, :] - pts[group], axis=-1)  # [N, P, K]
    nearest = d.argmin(-1)
    assert np.allclose(d.min(-1), 0.0) and np.all(nearest < n_spawn[group])


def test_town_traversal_params():
    town = crowdsim.load_town()
    p = S.make_params("town", path="B", day="Sat", time="19:00", town=town)
    assert int(p.scene.spawn_mode) == DEMAND and p.sim.walkers == WalkerParams()
    assert (int(p.path_i), int(p.day_i), int(p.time_i)) == (1, 5, 6)
    # 3 x 717 m / 8 m/s = 268.9 s -> 269 s, at 15 FPS
    assert int(p.max_steps_in_episode) == 269 * 15
    assert float(p.route.length_m) == pytest.approx(town.path("B").length_m, abs=1.0)
    with pytest.raises(TownError, match=r"path: unknown path 'D'"):
        S.make_params("town", path="D", town=town)
    with pytest.raises(DemandError, match=r"day: unknown day 'Someday'"):
        S.make_params("town", day="Someday", town=town)


def test_town_traversals_stack_and_vmap():
    town = crowdsim.load_town()
    ps = S.stack([S.town_params(path, "Sat", "19:00", town=town) for path in ("A", "C")])
    env = crowdsim.IntersectionEnv("town")
    obs, st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 2), ps)
    assert obs.grid.shape == (2, 3, 40, 30)
    # each starts at its own path's start, with only its own landmarks' pedestrians
    np.testing.assert_allclose(np.asarray(st.car.pos), np.asarray(ps.route.xy[:, 0]))
    assert np.all(~np.asarray(st.peds.present) | (np.asarray(ps.scene.slot_group) >= 0))
    assert np.asarray(st.peds.present).sum() > 0
    np.testing.assert_array_equal(np.asarray(jnp.stack([ps.path_i, ps.day_i])), [[0, 2], [5, 5]])
