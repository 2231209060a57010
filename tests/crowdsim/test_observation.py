"""The ego-centric grid: cells, relative speed and heading, footprint, ROI edges, duplicates."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdsim import pedestrians as P
from crowdsim.observation import ObsConfig, atan2, ego_grid, footprint_mask, observe
from crowdsim.scenarios import make_params
from crowdsim.vehicle import Vehicle

CFG = ObsConfig()
FOOT = footprint_mask(CFG, 4.5, 2.0)
HEADINGS = (0.0, 0.7, np.pi / 2, -2.5, np.pi)

# Jitted, the grids compile once per config and shape rather than once per jnp op.
_ego_grid = jax.jit(lambda *a, cfg: ego_grid(*a, cfg, FOOT), static_argnames="cfg")


@functools.cache
def _observe(cfg):
    """jit of observe(car, peds, cfg, footprint of the 4.5 m x 2.0 m car[, route])."""
    fp = footprint_mask(cfg, 4.5, 2.0)
    return jax.jit(lambda car, peds, route=None: observe(car, peds, cfg, fp, route))


def _world(local, yaw, origin):
    """Ego-frame points f[N, 2] to the world frame of an ego at `origin` with heading `yaw`."""
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.asarray(local, np.float64)
    return np.asarray(origin) + np.stack(
        [c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1]], axis=1
    )


def _grid(local, yaw, speed=0.0, ped_vel_local=None, active=None, origin=(3.0, -7.0)):
    """Grid with pedestrians at ego-frame points, walking with ego-frame velocities."""
    n = len(local)
    vel_local = np.zeros((n, 2)) if ped_vel_local is None else np.asarray(ped_vel_local, float)
    vel = _world(vel_local, yaw, (0.0, 0.0))
    obs = _ego_grid(
        np.asarray(origin, np.float32), np.float32(yaw), np.float32(speed),
        np.asarray(_world(local, yaw, origin), np.float32), np.asarray(vel, np.float32),
        np.asarray(vel, np.float32),
        np.ones(n, bool) if active is None else np.asarray(active), cfg=CFG,
    )
    return np.asarray(obs.grid), float(obs.speed)


def test_polynomial_atan2_matches_numpy():
    rng = np.random.default_rng(0)
    y, x = rng.normal(size=(2, 10000)).astype(np.float32)
    y[:4], x[:4] = [0.0, 1.0, -1.0, 0.0], [0.0, 0.0, 0.0, -1.0]  # axes and the origin
    got = np.asarray(jax.jit(atan2)(y, x))
    want = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    assert np.abs(got - want).max() < 5e-7
    assert got[0] == 0.0 and got[3] == pytest.approx(np.pi)


def test_shape_and_the_paper_ego_cell():
    assert CFG.shape == (3, 40, 30)
    assert CFG.ego_cell == (32, 15)
    g, _ = _grid(np.zeros((0, 2)), 0.0)
    assert g.shape == (3, 40, 30) and g.dtype == np.float32


def test_ego_footprint_cells():
    # 4.5 m x 2.0 m centred on the ego, 2.25 m ahead and behind: rows 27-36 (x from +2.5 down
    # to -2.5 m, the end rows overlap by 0.25 m) and columns 13-16 (y from +1 to -1 m).
    expected = np.zeros((40, 30), bool)
    expected[27:37, 13:17] = True
    np.testing.assert_array_equal(FOOT, expected)
    for yaw in HEADINGS:
        g, _ = _grid(np.zeros((0, 2)), yaw, speed=4.0)
        np.testing.assert_array_equal(g[0], expected.astype(np.float32))
        assert not g[1].any() and not g[2].any()  # the ego itself has no relative speed/heading


@pytest.mark.parametrize("yaw", HEADINGS)
def test_pedestrian_lands_in_its_cell_with_relative_speed_and_heading(yaw):
    # 5.2 m ahead and 2.3 m to the right: row floor((16 - 5.2)/0.5) = 21,
    # column floor((7.5 + 2.3)/0.5) = 19. It walks to the ego's left at 1.2 m/s while the ego
    # drives at 3 m/s: relative velocity (-3, 1.2) in the ego frame, |.| = sqrt(10.44) = 3.2311 m/s,
    # relative heading +90 degrees.
    g, speed = _grid([[5.2, -2.3]], yaw, speed=3.0, ped_vel_local=[[0.0, 1.2]])
    assert speed == 3.0
    occupied = np.argwhere(g[0] * ~FOOT)
    np.testing.assert_array_equal(occupied, [[21, 19]])
    assert g[1, 21, 19] == pytest.approx(np.sqrt(3.0**2 + 1.2**2), abs=1e-4)
    assert g[2, 21, 19] == pytest.approx(90.0, abs=1e-3)
    assert np.count_nonzero(g[1]) == 1 and np.count_nonzero(g[2]) == 1


@pytest.mark.parametrize("yaw", HEADINGS)
def test_oncoming_pedestrian_behind_and_left(yaw):
    # 3.1 m behind, 6.9 m left: row floor(19.1/0.5) = 38, column floor(0.6/0.5) = 1. Walking
    # towards the ego's rear (ego-frame heading 180 deg, up to rounding +-180) at 1.0 m/s, ego
    # at 2 m/s: relative velocity (-3, 0), 3 m/s.
    g, _ = _grid([[-3.1, 6.9]], yaw, speed=2.0, ped_vel_local=[[-1.0, 0.0]])
    assert g[0, 38, 1] == 1.0
    assert g[1, 38, 1] == pytest.approx(3.0, abs=1e-4)
    assert abs(g[2, 38, 1]) == pytest.approx(180.0, abs=1e-3)


def test_roi_edges_and_absent_pedestrians():
    # Row 0 holds 15.5 < x <= 16 and row 39 holds -4 < x <= -3.5; column 0 holds 7 < y <= 7.5.
    inside = [[15.9, 0.1], [-3.9, 0.1], [8.1, 7.4], [8.0, -7.4]]
    outside = [[16.1, 0.0], [-4.1, 0.0], [8.0, 7.6], [8.0, -7.6], [30.0, 30.0]]
    g, _ = _grid(inside + outside, 0.3)
    peds = g[0] * ~FOOT
    assert peds.sum() == 4
    assert peds[0, 14] == peds[39, 14] == peds[0 + 15, 0] == peds[16, 29] == 1.0
    # An inactive pedestrian in plain view is absent too.
    g, _ = _grid([[5.0, 0.1]], 0.3, active=[False])
    np.testing.assert_array_equal(g[0], FOOT.astype(np.float32))
    assert not g[1].any()


def test_shared_cell_takes_the_lowest_slot():
    # Two pedestrians in cell (20, 15) (x in (5.5, 6], y in (-0.5, 0]); slot 0 stands, slot 1
    # walks. Slot 0 gives layers 1 and 2 whatever the order of work inside the scatter.
    local = [[5.8, -0.2], [5.6, -0.4]]
    g, _ = _grid(local, 1.1, speed=2.0, ped_vel_local=[[0.0, 0.0], [1.5, 0.0]])
    assert g[0, 20, 15] == 1.0
    assert g[1, 20, 15] == pytest.approx(2.0, abs=1e-5)  # standing: relative speed = ego's
    g2, _ = _grid(local[::-1], 1.1, speed=2.0, ped_vel_local=[[1.5, 0.0], [0.0, 0.0]])
    assert g2[1, 20, 15] == pytest.approx(0.5, abs=1e-5)  # now the walker is in slot 0


def _reference(car_pos, car_yaw, car_speed, ped_pos, ped_vel, ped_heading, active):
    """A plain per-pedestrian loop over the same definition, in float64."""
    g = np.zeros((3, 40, 30))
    g[0] = FOOT
    taken = np.zeros((40, 30), bool)
    c, s = np.cos(car_yaw), np.sin(car_yaw)
    ego_v = car_speed * np.array([c, s])
    for i in range(len(ped_pos)):
        if not active[i]:
            continue
        d = ped_pos[i] - car_pos
        x, y = c * d[0] + s * d[1], -s * d[0] + c * d[1]
        r, k = int(np.floor((16.0 - x) / 0.5)), int(np.floor((7.5 - y) / 0.5))
        if not (0 <= r < 40 and 0 <= k < 30) or taken[r, k]:
            continue
        taken[r, k] = True
        g[0, r, k] = 1.0
        g[1, r, k] = np.linalg.norm(ped_vel[i] - ego_v)
        g[2, r, k] = np.rad2deg(-((car_yaw - ped_heading[i] + np.pi) % (2 * np.pi) - np.pi))
    return g


def test_matches_a_per_pedestrian_loop_on_random_crowds():
    rng = np.random.default_rng(5)
    fn = jax.jit(lambda *a: ego_grid(*a, CFG, FOOT).grid)
    for _ in range(20):
        n = 60
        car = rng.uniform(-20, 20, 2)
        yaw = rng.uniform(-np.pi, np.pi)
        v = rng.uniform(0, 10)
        pos = car + rng.uniform(-18, 18, (n, 2))
        vel = rng.uniform(-1.8, 1.8, (n, 2))
        head = np.arctan2(vel[:, 1], vel[:, 0])
        act = rng.uniform(size=n) < 0.8
        f32 = [np.float32(x) for x in (yaw, v)]
        got = np.asarray(fn(car.astype(np.float32), f32[0], f32[1], pos.astype(np.float32),
                            vel.astype(np.float32), vel.astype(np.float32), act))
        # Compare on float32 inputs so both sides bin the same points.
        want = _reference(car.astype(np.float32).astype(float), float(f32[0]), float(f32[1]),
                          pos.astype(np.float32).astype(float), vel.astype(np.float32),
                          head.astype(np.float32), act)
        mismatch = np.abs(got - want) > 1e-3
        # A centre within float32 rounding of a cell edge may bin differently: allow none here
        # but report where, should one ever show up.
        assert not mismatch.any(), np.argwhere(mismatch)[:5]


_NO_SCENE = make_params("intersection-3way").scene  # group 0 of a scene, for walking()
_jit_walking = jax.jit(lambda pos, dest, speed: P.walking(pos, dest, speed, _NO_SCENE))


def _walking(pos, dest, speed):
    return _jit_walking(*(np.asarray(a, np.float32) for a in (pos, dest, speed)))


def test_observe_reads_walking_direction_from_the_state():
    car = Vehicle(pos=np.zeros(2, np.float32), yaw=np.float32(0.0), speed=np.float32(0.0),
                  seg=np.int32(0), progress_m=np.float32(0.0), arrived=np.asarray(False))
    peds = _walking([[4.2, 0.2]], [[4.2, -9.8]], [1.0])
    peds = peds.replace(waiting=np.array([True]))
    g = np.asarray(_observe(CFG)(car, peds).grid)
    # Waiting: no velocity, but it faces its destination (-90 degrees). Cell (23, 14).
    assert g[0, 23, 14] == 1.0 and g[1, 23, 14] == 0.0
    assert g[2, 23, 14] == pytest.approx(-90.0, abs=1e-4)


SUB = ObsConfig(subcell=True)


_PAD = 8  # pedestrians padded to this many (inactive) slots: one compiled grid for every n
_standing_grid = jax.jit(lambda origin, yaw, pos, active: ego_grid(
    origin, yaw, jnp.float32(3.0), pos, jnp.zeros_like(pos), jnp.zeros_like(pos), active, SUB,
    FOOT).grid)


def _subcell_grid(local, yaw=0.4, origin=(1.0, 2.0)):
    n = len(local)
    world = np.zeros((max(_PAD, n), 2))
    world[:n] = _world(local, yaw, origin)
    grid = _standing_grid(np.asarray(origin, np.float32), np.float32(yaw),
                          np.asarray(world, np.float32), np.arange(len(world)) < n)
    return np.asarray(grid)


def test_subcell_layers_by_hand():
    # (5.8, -0.2) lies in cell (20, 15): x in (5.5, 6], centre 5.75; y in (-0.5, 0], centre
    # -0.25. Offsets in cells: +0.1 along, +0.1 across. (1.0, 3.4): cell (30, 8), centres
    # (0.75, 3.25): +0.5 along (the cell's front edge), +0.3 across.
    g = _subcell_grid([[5.8, -0.2], [1.0, 3.4]])
    assert SUB.shape == (5, 40, 30) and g.shape == (5, 40, 30) and CFG.shape == (3, 40, 30)
    assert g[3, 20, 15] == pytest.approx(0.1, abs=1e-4)
    assert g[4, 20, 15] == pytest.approx(0.1, abs=1e-4)
    assert g[3, 30, 8] == pytest.approx(0.5, abs=1e-4)
    assert g[4, 30, 8] == pytest.approx(0.3, abs=1e-4)
    # Only the pedestrians' cells carry offsets; the first three layers are the paper's grid.
    assert np.count_nonzero(g[3:]) == 4
    np.testing.assert_array_equal(g[:3], _grid([[5.8, -0.2], [1.0, 3.4]], 0.4, 3.0,
                                               origin=(1.0, 2.0))[0])


_CELLS = st.tuples(st.integers(0, 39), st.integers(0, 29), st.floats(0.02, 0.98),
                   st.floats(0.02, 0.98))


@settings(max_examples=60, deadline=None)
@given(st.lists(_CELLS, min_size=1, max_size=6, unique_by=lambda p: (p[0], p[1])),
       st.floats(-np.pi, np.pi))
def test_subcell_offsets_give_the_position_back(cells, yaw):
    """A pedestrian a fraction (fr, fc) into cell (r, c) from its far/left edges has offsets
    (0.5 - fr, 0.5 - fc), so cell centre + offset x cell_m is its ego-frame position."""
    points = [(16.0 - (r + fr) * 0.5, 7.5 - (c + fc) * 0.5) for r, c, fr, fc in cells]
    g = _subcell_grid(points, yaw)
    for (r, c, fr, fc), (x, y) in zip(cells, points):
        assert g[0, r, c] == 1.0
        assert g[3, r, c] == pytest.approx(0.5 - fr, abs=1e-3)
        assert g[4, r, c] == pytest.approx(0.5 - fc, abs=1e-3)
        assert 16.0 - (r + 0.5) * 0.5 + 0.5 * g[3, r, c] == pytest.approx(x, abs=1e-3)
        assert 7.5 - (c + 0.5) * 0.5 + 0.5 * g[4, r, c] == pytest.approx(y, abs=1e-3)
    assert np.count_nonzero(g[0] * (1 - FOOT) + np.any(g[3:] != 0, axis=0)) <= len(cells)


def test_subcell_and_velocity_must_be_bools():
    with pytest.raises(ValueError, match="subcell"):
        ObsConfig(subcell=1)
    with pytest.raises(ValueError, match=r"ObsConfig.velocity: must be .* \(got 'yes'\)"):
        ObsConfig(velocity="yes")


@pytest.mark.parametrize("subcell", [False, True])
@pytest.mark.parametrize("yaw", HEADINGS)
def test_velocity_layers_by_hand(subcell, yaw):
    # Two pedestrians in ego-frame cells (20, 15) and (30, 8) walking (1.2, -0.5) m/s (ahead,
    # to the right) and (0, 1.8) m/s (to the left), the car at 3 m/s: the velocity layers
    # hold those ego-frame velocities at any car heading; layers 1-2 stay relative.
    cfg = ObsConfig(subcell=subcell, velocity=True)
    local, vel_local = [[5.8, -0.2], [1.0, 3.4]], np.array([[1.2, -0.5], [0.0, 1.8]])
    vel = _world(vel_local, yaw, (0.0, 0.0))
    origin = (1.0, 2.0)
    obs = _ego_grid(np.asarray(origin, np.float32), np.float32(yaw), np.float32(3.0),
                    np.asarray(_world(local, yaw, origin), np.float32),
                    np.asarray(vel, np.float32), np.asarray(vel, np.float32),
                    np.ones(2, bool), cfg=cfg)
    g = np.asarray(obs.grid)
    along = 5 if subcell else 3
    assert cfg.n_layers == along + 2 and g.shape == (along + 2, 40, 30)
    np.testing.assert_allclose(g[along:, 20, 15], [1.2, -0.5], atol=1e-5)
    np.testing.assert_allclose(g[along:, 30, 8], [0.0, 1.8], atol=1e-5)
    rest = g[along:].copy()
    rest[:, [20, 30], [15, 8]] = 0.0
    assert not rest.any()  # only the pedestrians' cells carry velocities
    assert g[1, 20, 15] == pytest.approx(np.hypot(1.2 - 3.0, -0.5), abs=1e-5)
    np.testing.assert_array_equal(g[:3], _grid(local, yaw, 3.0, vel_local, origin=origin)[0])


def test_velocity_layers_read_zero_for_waiting_pedestrians():
    # observe() takes the walking velocity from the state: a waiting pedestrian shows 0.
    cfg = ObsConfig(velocity=True)
    car = Vehicle(pos=np.zeros(2, np.float32), yaw=np.float32(0.0), speed=np.float32(4.0),
                  seg=np.int32(0), progress_m=np.float32(0.0), arrived=np.asarray(False))
    peds = _walking([[5.0, 0.0], [6.0, 2.0]], [[5.0, 8.0], [6.0, 12.0]], [1.5, 1.0])
    peds = peds.replace(waiting=np.array([False, True]))
    g = np.asarray(_observe(cfg)(car, peds).grid)
    r0, c0 = 22, 15  # (5, 0): x in (4.5, 5], y in (-0.5, 0]
    r1, c1 = 20, 11  # (6, 2): x in (5.5, 6], y in (1.5, 2]
    np.testing.assert_allclose(g[3:, r0, c0], [0.0, 1.5], atol=1e-6)
    np.testing.assert_array_equal(g[3:, r1, c1], [0.0, 0.0])
    assert g[0, r1, c1] == 1.0


def test_path_layer_marks_the_route_ahead_and_pedestrians_keep_it():
    """At reset in the 3-way intersection (the car at its path's start) and mid-turn, the
    last layer is 1 exactly in the cells holding the route's next points every half metre,
    rasterised here in NumPy from the route; a pedestrian on the path writes its own layers
    and leaves the path layer as it is; without the route the layer is refused."""
    import crowdsim
    from crowdsim.observation import PATH_WAYPOINTS

    cfg = ObsConfig(subcell=True, velocity=True, path=True)
    assert cfg.n_layers == 8 and cfg.n_pedestrian_layers == 7
    env, params = crowdsim.make("intersection-3way", obs=cfg)
    _, state = jax.jit(env.reset)(jax.random.key(0), params)
    route = params.route
    xy = np.asarray(route.xy)
    n = int(route.n)
    fp = footprint_mask(cfg, 4.5, 2.0)
    observe_ = _observe(cfg)  # observe(car, peds, cfg, fp, route), jitted
    nobody = state.peds.replace(active=np.zeros_like(state.peds.active))
    for seg in (0, 40):
        car = state.car.replace(pos=xy[seg], seg=np.int32(seg),
                                yaw=np.float32(np.arctan2(*(xy[seg + 1] - xy[seg])[::-1])))
        want = np.zeros((40, 30), np.float32)
        idx = np.minimum(seg + np.arange(PATH_WAYPOINTS + 1), n - 1)
        pts = [xy[idx[0]]]
        for a, b in zip(xy[idx[:-1]], xy[idx[1:]]):
            pts += [0.5 * (a + b), b]
        c, s = np.cos(float(car.yaw)), np.sin(float(car.yaw))
        for p in pts:
            d = p - np.asarray(car.pos)
            x, y = c * d[0] + s * d[1], -s * d[0] + c * d[1]
            r, k = int(np.floor((16.0 - x) / 0.5)), int(np.floor((7.5 - y) / 0.5))
            if 0 <= r < 40 and 0 <= k < 30:
                want[r, k] = 1.0
        grid = np.asarray(observe_(car, nobody, route).grid)
        np.testing.assert_array_equal(grid[-1], want)
        assert want.sum() >= 20
        np.testing.assert_array_equal(grid[:-1, :, :][1:], 0.0)  # nobody about
    # A pedestrian standing on the path, 6 m ahead: its cell shows it in layers 0-6, and the
    # path layer is unchanged.
    on_path = xy[46]
    pos, dest, active = (np.array(a) for a in (nobody.pos, nobody.dest, nobody.active))
    pos[0], dest[0], active[0] = on_path, on_path, True
    peds = nobody.replace(pos=pos, dest=dest, active=active)
    with_ped = np.asarray(observe_(car, peds, route).grid)
    np.testing.assert_array_equal(with_ped[-1], grid[-1])
    assert with_ped[0].sum() == grid[0].sum() + 1
    with pytest.raises(ValueError, match="path"):
        jax.jit(lambda car, peds: observe(car, peds, cfg, fp))(car, peds)


_CELLS_AND_PAGES_CFG = ObsConfig(subcell=True, velocity=True)


@functools.cache
def _cells_and_pages(page_size: int):
    """jit: (cell, values) of pedestrian_cells, and every page of pedestrian_pages stacked
    (as many pages as the slots could fill) with the page count."""
    from crowdsim.observation import pedestrian_cells, pedestrian_pages

    cfg = _CELLS_AND_PAGES_CFG

    def both(*args):
        cell, values = pedestrian_cells(*args, cfg)
        n_pages, page = pedestrian_pages(*args, cfg, page_size)
        most = -(-args[3].shape[0] // page_size)
        pages = jax.vmap(page)(jnp.arange(most, dtype=jnp.int32))
        return cell, values, pages, n_pages

    return jax.jit(both)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 40), page_size=st.sampled_from([1, 3, 8]),
       spread=st.sampled_from([4.0, 12.0, 30.0]))
def test_pages_hold_exactly_the_writes_of_pedestrian_cells_in_slot_order(seed, n, page_size,
                                                                         spread):
    """Crowds with shared cells, pedestrians out of view and inactive slots: the pages, in
    order, write the cells pedestrian_cells writes, in slot order, with its values, and the
    page count is that of the writers."""
    rng = np.random.default_rng(seed)
    car = rng.uniform(-5, 5, 2).astype(np.float32)
    pos = (car + rng.uniform(-spread, spread, (n, 2))).astype(np.float32)
    pos[rng.uniform(size=n) < 0.3] = pos[0]  # some share slot 0's cell
    vel = rng.uniform(-1.8, 1.8, (n, 2)).astype(np.float32)
    args = (car, np.float32(rng.uniform(-np.pi, np.pi)), np.float32(rng.uniform(0, 10)), pos,
            vel, vel, rng.uniform(size=n) < 0.8)
    cell, values, (p_cell, p_values), n_pages = _cells_and_pages(page_size)(*args)
    n_cells = _CELLS_AND_PAGES_CFG.n_rows * _CELLS_AND_PAGES_CFG.n_cols
    cell, values = np.asarray(cell), np.asarray(values)
    p_cell = np.asarray(p_cell).reshape(-1)  # [pages * K] in rank order
    p_values = np.asarray(p_values).transpose(1, 0, 2).reshape(values.shape[0], -1)
    writes, paged = cell < n_cells, p_cell < n_cells
    np.testing.assert_array_equal(p_cell[paged], cell[writes])
    # the same arithmetic on other vector widths: equal up to a multiply-add's rounding
    np.testing.assert_allclose(p_values[:, paged], values[:, writes], rtol=1e-6, atol=1e-6)
    assert not paged[int(n_pages) * page_size:].any()  # nothing past the last page
    assert int(n_pages) == -(-int(writes.sum()) // page_size)


@pytest.mark.parametrize("page_size", [0, -2, 1.5, True])
def test_pages_need_a_positive_whole_page_size(page_size):
    from crowdsim.observation import pedestrian_pages

    z = np.zeros((3, 2), np.float32)
    with pytest.raises(ValueError, match="page_size"):
        pedestrian_pages(z[0], 0.0, 0.0, z, z, z, np.ones(3, bool), CFG, page_size)
