import math
from dataclasses import dataclass
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

import crowdsim
from crowdsim import pedestrians as ped_lib
from crowdsim import render
from crowdsim.__main__ import main
from crowdsim.driver import ACCELERATE_2
from crowdsim.observation import ObsConfig
from crowdsim.render import record_run, save_frame_png, save_town_png, save_traversal_gif
from crowdsim.rollout import run_key, town_roads
from crowdsim.vehicle import Vehicle, VehicleParams
from crowdsim.world import segment_road


@pytest.fixture(scope="module")
def render_short_run():
    """Four seconds of path B, Sat 11:00, every 5th frame kept."""
    town = crowdsim.load_town()
    return town, record_run(jax.random.key(0), town, "B", "Sat", "11:00", seconds=4.0, every=5)


def test_render_town_and_traversal(tmp_path, render_short_run):
    town, rec = render_short_run
    png = save_town_png(town, tmp_path / "town.png")
    with Image.open(png) as im:
        assert im.size[0] > 500
    assert rec["car_xy"].shape == (12, 2) and rec["ped_xy"].shape[0] == 12
    assert np.all(np.diff(rec["car_xy"][:, 1]) < 0.0)  # path B starts southwards
    gif = save_traversal_gif(town, rec, tmp_path / "t.gif", title="test")
    with Image.open(gif) as im:
        assert im.n_frames == 12
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.gif", "town.png"]  # no temp left


def _edges(poly):
    """The two side lengths and the long side's direction (radians, mod pi) of a rectangle
    patch, from its vertices in data coordinates."""
    xy = poly.get_transform().transform(poly.get_xy()[:4])
    xy = poly.axes.transData.inverted().transform(xy)
    a, b = xy[1] - xy[0], xy[2] - xy[1]
    long_side = a if np.hypot(*a) >= np.hypot(*b) else b
    return (max(np.hypot(*a), np.hypot(*b)), min(np.hypot(*a), np.hypot(*b)),
            math.atan2(long_side[1], long_side[0]) % math.pi, xy)


def test_a_replay_without_grids_records_the_same_run(render_short_run):
    """grids=False (for callers that do not draw) skips the grid and changes nothing else."""
    town, rec = render_short_run
    bare = record_run(jax.random.key(0), town, "B", "Sat", "11:00", seconds=4.0, every=5,
                      grids=False)
    assert bare["grid"] is None and rec["grid"] is not None
    for name, value in rec.items():
        if name != "grid":
            np.testing.assert_array_equal(np.asarray(bare[name]), np.asarray(value), name)


def test_render_replay_frame_draws_the_models_extents(tmp_path, render_short_run):
    town, rec = render_short_run
    f = 7
    view = render.ReplayView(town, rec, "extents")
    view.show(f)
    patches = view.map_ax.patches
    lanes = [p for p in patches if p.get_gid() == "carriageway"]
    rows = town_roads(town)  # the roads, then the fillets of the paths' turns
    assert len(lanes) == len(rows) > len(town.roads)
    for poly, (a, b), row in zip(lanes, town.roads, rows):
        length, width, _, xy = _edges(poly)
        assert width / 2 == pytest.approx(town.lane_width_m, abs=1e-4)  # two lanes
        assert width / 2 == pytest.approx(row[5], abs=1e-4)  # the walkers' rectangle
        assert length == pytest.approx(np.linalg.norm(b - a) + 2 * town.lane_width_m, abs=1e-3)
        assert xy.mean(axis=0) == pytest.approx((a + b) / 2, abs=1e-3)
    for poly, row in zip(lanes[len(town.roads):], rows[len(town.roads):]):  # the fillets
        length, width, _, xy = _edges(poly)
        assert sorted([length, width]) == pytest.approx(sorted(2 * row[4:6]), abs=1e-4)
        assert xy.mean(axis=0) == pytest.approx(row[0:2], abs=1e-3)
    assert len([p for p in patches if p.get_gid() == "kerb"]) == len(rows)
    (car,) = [p for p in patches if p.get_gid() == "car"]
    length, width, axis, xy = _edges(car)
    vp = VehicleParams()
    assert length == pytest.approx(vp.length_m, abs=1e-4)
    assert width == pytest.approx(vp.width_m, abs=1e-4)
    yaw = float(rec["car_yaw"][f]) % math.pi
    assert min(abs(axis - yaw), math.pi - abs(axis - yaw)) < 1e-4
    assert xy.mean(axis=0) == pytest.approx(rec["car_xy"][f], abs=1e-4)
    # the front mark lies in the front half of the body
    (front,) = [p for p in patches if p.get_gid() == "car_front"]
    heading = np.array([math.cos(rec["car_yaw"][f]), math.sin(rec["car_yaw"][f])])
    assert np.all((front.get_xy() - rec["car_xy"][f]) @ heading > 0.0)
    # every active walker is drawn once, in the colour of its state; the grid is the record's
    drawn = sum(len(view.map_ax.findobj(lambda a, k=k: a.get_gid() == f"walkers_{k}")[0]
                    .get_offsets()) for k in range(4))
    assert drawn == int(rec["ped_active"][f].sum())
    assert rec["grid"].shape == (12,) + ObsConfig().shape
    occ = np.asarray(view._occ.get_array())
    assert np.all(occ[rec["footprint"]] == 2.0)
    view.close()
    png = save_frame_png(town, rec, f, tmp_path / "frame.png", title="a frame")
    with Image.open(png) as im:
        assert im.size[0] > 800
    assert png.stat().st_size < 200_000


def _step_walkers(peds, scene, car, n_frames, fps=15):
    walkers, vehicle = ped_lib.WalkerParams(), VehicleParams()
    step = jax.jit(lambda p, f: ped_lib.step(p, car, scene, vehicle, walkers, f, 1.0 / fps))
    hist = []
    for frame in range(n_frames):
        peds, _ = step(peds, frame + 1)
        on_road = ped_lib.on_carriageway(peds.pos, ped_lib.carriageways(peds, scene))
        hist.append([np.asarray(x) for x in (on_road,
                                             peds.wait_s, peds.waiting, peds.leg)])
    return [np.stack(x) for x in zip(*hist)]


def test_render_walker_states_of_hand_made_walkers():
    fps, timeout = 15, ped_lib.WalkerParams().timeout_s
    road = segment_road((-50.0, 0.0), (50.0, 0.0), 3.5)  # carriageway |y| <= 3.5 m
    # group 0: both sidewalks; group 1: one point on the near sidewalk only
    points = np.array([[[-20.0, -6.0], [20.0, -6.0], [0.0, 10.0]],
                       [[-30.0, -6.0], [-30.0, -6.0], [-30.0, -6.0]]], np.float32)
    scene = SimpleNamespace(points=jnp.asarray(points), n_points=jnp.array([3, 1]),
                            n_spawn_points=jnp.array([3, 1]),
                            roads=jnp.asarray(np.stack([road[None], road[None]])))
    car = Vehicle(pos=jnp.array([4.0, 0.0]), yaw=jnp.float32(0.0), speed=jnp.float32(0.0),
                  seg=jnp.int32(0), progress_m=jnp.float32(0.0), arrived=jnp.asarray(False))
    # walking on the sidewalk; at the kerb (its edge 0.02 m short of it), the car 3.0 m away;
    # crossing; at the kerb, about to time out (its only other point is back on its own
    # sidewalk)
    pos = [[-10.0, -6.0], [0.0, -3.82], [-10.0, 0.0], [-2.0, -3.82]]
    dest = [[20.0, -6.0], [0.0, 10.0], [-10.0, 10.0], [-2.0, 10.0]]
    peds = ped_lib.walking(pos, dest, 1.0, scene, group=[0, 0, 0, 1])
    before = np.array([0.0, 0.0, 0.0, timeout - 0.5 / fps], np.float32)
    peds = peds.replace(wait_s=jnp.asarray(before))
    on_road, wait_s, waiting, leg = _step_walkers(peds, scene, car, 6, fps)
    states = render.walker_states(on_road, wait_s, waiting, leg, fps=fps, timeout_s=timeout,
                                  wait_s_before=before)
    want = [render.SIDEWALK_WALKING, render.KERB_WAITING, render.ON_CARRIAGEWAY, render.GAVE_UP]
    assert (states == np.array(want)).all(), states
    assert leg[-1, 3] == 1 and not on_road[:, 3].any()  # it turned away along its sidewalk
    # without the long wait behind it, the fourth walker only waits
    peds = peds.replace(wait_s=jnp.zeros(4))
    on_road, wait_s, waiting, leg = _step_walkers(peds, scene, car, 6, fps)
    states = render.walker_states(on_road, wait_s, waiting, leg, fps=fps, timeout_s=timeout)
    assert (states[:, 3] == render.KERB_WAITING).all()


@dataclass(frozen=True)
class _FlatOut:
    """A driver that never brakes: it runs into somebody soon."""

    def __call__(self, view):
        return jnp.int32(ACCELERATE_2)


def test_render_marks_each_contact_where_and_when_it_happened():
    town = crowdsim.load_town()
    rec = record_run(jax.random.key(1), town, "A", "Sat", "19:00", seconds=10.0, every=5,
                     driver=_FlatOut())
    assert rec["collisions"] >= 1
    n = len(rec["contact_xy"])
    assert n == rec["collisions"] == len(rec["contact_t_s"]) == len(rec["contact_frame"])
    gap = [float(ped_lib.body_gap(jnp.asarray(xy[None]), jnp.asarray(cxy), cyaw,
                                  VehicleParams())[0])
           for xy, cxy, cyaw in zip(rec["contact_xy"], rec["contact_car_xy"],
                                    rec["contact_car_yaw"])]
    assert max(gap) <= 0.0  # each is a contact by the model's own test, where it is marked
    first = int(np.argmin(rec["contact_frame"]))
    f = int(rec["contact_frame"][first])
    assert 0 < f < len(rec["t_s"])
    assert rec["t_s"][f] >= rec["contact_t_s"][first] > rec["t_s"][f - 1]
    view = render.ReplayView(town, rec, "contact")
    (marks,) = view.map_ax.findobj(lambda a: a.get_gid() == "contacts")
    view.show(f - 1)
    assert len(marks.get_offsets()) == int(np.sum(rec["contact_frame"] <= f - 1))
    for g in (f, len(rec["t_s"]) - 1):  # from its frame on
        view.show(g)
        offsets = np.asarray(marks.get_offsets())
        assert np.min(np.linalg.norm(offsets - rec["contact_xy"][first], axis=1)) < 1e-4
    view.close()


def test_a_replayed_run_is_the_engines_run():
    town = crowdsim.load_town()
    grid = crowdsim.traversal_grid(town, paths=["C"], days=["Sun"], times=["07:00"])
    key = jax.random.key(5)
    sim = crowdsim.simulate_traversals(key, town, grid, 2, chunk_size=32)
    for r in range(2):
        rec = record_run(run_key(key, 0, r), town, "C", "Sun", "07:00", every=15)
        assert rec["arrived"] == (not sim.stalled[0, r])
        assert rec["duration_s"] == pytest.approx(float(sim.duration_s[0, r]), abs=1e-4)  # frames
        assert rec["collisions"] == int(sim.collisions[0, r])
        # cut one second (15 frames) after the arrival frame, every 15th frame kept
        frames = round(rec["duration_s"] * 15) - 1 + 15
        assert len(rec["car_xy"]) == -(-frames // 15)


def test_simulate_command_prints_a_summary(capsys):
    main(["simulate", "--path", "C", "--day", "Sun", "--time", "07:00", "--runs", "2"])
    out = capsys.readouterr().out
    assert "C Sun 07:00" in out and "collisions" in out


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["simulate", "--day", "Funday"], "Funday"),
        (["simulate", "--path", "Z"], "'Z'"),
        (["simulate", "--runs", "0"], "--runs"),
        (["render", "--time", "08:00"], "--time"),
        (["render", "--run", "-1"], "--run"),
        (["render", "--seconds", "0"], "--seconds"),
        (["render", "--checkpoint", "/no/such/controller.msgpack"], "--checkpoint"),
    ],
)
def test_bad_options_fail_with_one_message(argv, fragment, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert fragment in capsys.readouterr().err
