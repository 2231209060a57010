"""The collision diagnosis: its NumPy classifier on hand-made trajectories, and the command on a
tiny sample (its records are the engine's and the env's collisions)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import crowdsim
from crowdsim.driver import DriverInput
from crowdsim.observation import ObsConfig
from crowdsim.vehicle import VehicleParams
from train import diagnose as dg
from train.guide import GuideParams
from train.teacher import LOOKAHEAD_CLEARANCE_M

FPS = 15
# The paper's grid, 16 m ahead of the car's centre; stopping time = v / 6 + 3 / 15 s.
GEO = dg.geometry(VehicleParams(), FPS, 3, ObsConfig())


def _straight(x0, speed, n_frames):
    """A car driving along +x at `speed` m/s: (xy f64[F, 2], yaw f64[F], speed f64[F])."""
    x = x0 + speed * np.arange(n_frames) / FPS
    return np.stack([x, np.zeros(n_frames)], 1), np.zeros(n_frames), np.full(n_frames, speed)


def _touching(car_xy, walker_xy):
    """bool[F, 1]: the walker's disc overlaps the car body (the engine's contact test)."""
    local = dg.to_local(walker_xy, car_xy, np.zeros(len(car_xy)))
    return (dg._box_distance(local, 2.25, 1.0) <= 0.3)[:, None]


def _classify(car, walker_xy):
    xy, yaw, speed = car
    touching = _touching(xy, walker_xy)
    f = len(xy)
    recs = dg.classify_contacts(xy, yaw, speed, walker_xy[:, None], np.ones((f, 1), bool),
                                touching, np.ones((f, 1), bool), GEO)
    assert len(recs) == 1
    return recs[0]


def test_a_walker_standing_in_the_lane_ahead_is_avoidable():
    car = _straight(0.0, 5.0, 80)  # car centre at x = k / 3 m after frame k
    walker = np.tile([20.0, 0.0], (80, 1))
    rec = _classify(car, walker)
    # Contact when the bumper (x + 2.25) is within 0.3 m: x >= 17.45, frame 53. In the grid
    # from 16 m ahead of the centre: x >= 4, frame 12; in the swept path all along.
    assert rec["contact_frame"] == 53 and rec["t0_frame"] == 12
    assert rec["lead_s"] == pytest.approx(41 / 15)
    assert rec["stopping_s"] == pytest.approx(5 / 6 + 0.2)
    assert rec["class"] == dg.AVOIDABLE
    assert rec["at"] == "front" and rec["car_speed_mps"] == 5.0


def test_a_walker_stepping_in_just_ahead_of_the_bumper_is_the_speed_choice():
    car = _straight(1.25, 8.0, 40)  # bumper at 19.5 m, 0.5 m short of the walker, at frame 30
    k = np.arange(40)
    walker = np.stack([np.full(40, 20.0), np.maximum(1.25 - 0.1 * (k - 30), 1.15)], 1)
    rec = _classify(car, walker)
    # Frame 29: 1.35 m left of the centre line, 0.35 m from any box: not in the path. Frame 30:
    # 1.25 m, within 0.3 m of the later boxes (not yet touching); frame 31: touching.
    assert rec["contact_frame"] == 31 and rec["t0_frame"] == 30
    assert rec["lead_s"] == pytest.approx(1 / 15)
    assert rec["stopping_s"] == pytest.approx(8 / 6 + 0.2)
    assert rec["class"] == dg.SPEED


def test_a_walker_walking_into_the_side_of_the_car_is_other():
    car = _straight(0.0, 5.0, 60)
    k = np.arange(60)
    # Walks toward the centre line at 1.5 m/s (0.1 m a frame) at x = 10, beside the car's
    # middle when it reaches y = 1.25 (frame 30: car centre x = 10).
    walker = np.stack([np.full(60, 10.0), 1.25 + 0.1 * (30 - k)], 1)
    rec = _classify(car, walker)
    # At frame 29 it is 1.35 m out, 0.35 m from every box up to the contact: never in the way.
    assert rec["contact_frame"] == 30 and rec["t0_frame"] == 30
    assert rec["lead_s"] == 0.0 and rec["class"] == dg.OTHER
    assert rec["at"] == "side"


def test_a_walker_counts_from_when_it_entered_the_grid():
    car = _straight(0.0, 10.0, 70)  # x = 2k / 3
    walker = np.tile([40.1, 0.0], (70, 1))  # in the swept path from frame 0
    rec = _classify(car, walker)
    # In the grid once 40.1 - x <= 16: frame 37; contact once x >= 37.55: frame 57. In the
    # path for 3.8 s, but in view for 20 frames, less than the stopping time at 10 m/s.
    assert rec["t0_frame"] == 37 and rec["contact_frame"] == 57
    assert rec["lead_s"] == pytest.approx(20 / 15)
    assert rec["stopping_s"] == pytest.approx(10 / 6 + 0.2)
    assert rec["class"] == dg.SPEED
    # Outside the grid sideways too: the same walker 8 m to the left never enters it.
    assert not dg.in_grid(np.array([[5.0, 7.6]]), ObsConfig())[0]
    assert dg.in_grid(np.array([[5.0, 7.4], [-3.9, 0.0]]), ObsConfig()).all()


@pytest.mark.filterwarnings("ignore:crowdsim. the Monte Carlo runs go to 1 CPU device")
def test_the_command_classifies_every_collision_of_the_sample(tmp_path, capsys):
    from crowdsim import make
    from crowdsim.evaluate import evaluate, rule_based_policy

    seed = 20261222  # a validation seed whose first 8 3-way episodes hold collisions
    code = dg.main(["--runs", "1", "--paths", "C", "--days", "Sun", "--times", "07:00",
                    "--episodes", "8", "--driver", "rule", "--seed", str(seed),
                    "--out", str(tmp_path)])
    assert code == 0
    out = capsys.readouterr().out
    assert "(a) avoidable" in out and "intersection-3way" in out
    doc = json.loads((tmp_path / "diagnosis.json").read_text())
    recs = doc["collisions"]
    town = [r for r in recs if r["world"] == "town"]
    assert len(town) == doc["town"]["collisions"]  # the engine's count
    assert 0 <= doc["town"]["time_outs"] <= doc["town"]["runs"]
    assert 0 < doc["town"]["mean_duration_s"] < 3600 and np.isfinite(doc["town"]["mean_duration_s"])
    assert "mean travel time" in out and "time-outs:" in out
    assert len(doc["time_outs"]) == doc["town"]["time_outs"]  # each time-out replayed
    for stall in doc["time_outs"]:
        assert 0 <= stall["stopped_s"] <= stall["seconds"]
        assert sum(stall["nearest"].values()) == pytest.approx(stall["stopped_s"])
    for scen in dg.SCENARIOS:
        mine = [r for r in recs if r.get("scenario") == scen]
        assert len(mine) == doc["intersections"][scen]["contacts"]  # the env's count
    env, params = make("intersection-3way")
    res = evaluate(env, params, rule_based_policy(), jax.random.key(seed), 8, chunk_size=8)
    episodes = sorted({r["episode"] for r in recs if r.get("scenario") == "intersection-3way"})
    assert episodes == np.flatnonzero(res.collision).tolist() and episodes
    # the time-outs profiled are the env evaluation's time-outs, each a whole episode long
    stalls = doc["intersection_time_outs"]["intersection-3way"]
    assert [x["episode"] for x in stalls] == np.flatnonzero(res.timeout).tolist() and stalls
    assert doc["intersections"]["intersection-3way"]["time_outs"] == len(stalls)
    for stall in stalls:
        assert stall["seconds"] == pytest.approx(int(params.max_steps_in_episode) / FPS)
        assert 0 <= stall["stopped_s"] <= stall["seconds"]
        assert sum(stall["nearest"].values()) == pytest.approx(stall["stopped_s"])
    assert "intersection-3way time-outs:" in out
    for r in recs:
        assert r["class"] in ("a", "b", "c") and r["at"] in ("front", "side")
        assert isinstance(r["on_carriageway"], bool) and r["car_speed_mps"] >= 0


@pytest.mark.parametrize("argv, named", [
    (["--driver", "rule", "--guide-fast", "7"], "--guide-fast: only for --driver guide"),
    (["--driver", "guide", "--guide-fast", "0"], "--guide-fast: must be a speed > 0"),
    (["--driver", "guide", "--guide-fast", "nan"], "--guide-fast: must be a speed > 0"),
    (["--driver", "rule", "--guide-yields-at-kerb"],
     "--guide-yields-at-kerb: only for --driver guide or cautious"),
    (["--driver", "guide", "--clear-on-road-only"],
     "--clear-on-road-only: only for --driver lookahead"),
    (["--driver", "rule", "--clearance", "0.2"], "--clearance: only for --driver lookahead"),
    (["--driver", "lookahead", "--clearance", "-1"], "--clearance: must be a distance >= 0"),
    (["--driver", "guide", "--reaction-frames", "6"],
     "--reaction-frames: only for --driver lookahead"),
    (["--driver", "lookahead", "--reaction-frames", "-1"], "--reaction-frames: must be 0 or more"),
])
def test_a_bad_guide_speed_is_named_before_any_work(argv, named, tmp_path, capsys):
    assert dg.main(argv + ["--out", str(tmp_path / "out")]) == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_the_teachers_with_the_look_ahead_brake_whenever_either_driver_does():
    """guide_lookahead / cautious_lookahead: in every state the lower throttle of the guide
    (the cautious driver) and the look-ahead, its clearance as asked; held as the guide's."""
    from train.guide import guide_action

    env, params = crowdsim.make("intersection-3way")
    both, _ = dg.make_driver("guide_lookahead", guide_yield_kerb=True, clear_on_road_only=True)
    cautious, _ = dg.make_driver("cautious_lookahead", clearance_m=0.25, reaction_frames=6)
    assert both.base.params.yield_kerb and both.look.clear_on_road_only
    assert isinstance(cautious.base, dg.CautiousDriver) and not cautious.look.clear_on_road_only
    assert cautious.look.clearance_m == 0.25 and both.look.clearance_m == LOOKAHEAD_CLEARANCE_M
    assert cautious.look.reaction_frames == 6 and both.look.reaction_frames == 0
    assert both.frames_per_decision == both.base.frames_per_decision == 3

    @jax.jit
    def actions(st):
        view = DriverInput(car=st.car, route=params.route, peds=st.peds)
        scene = params.scene
        return (both.in_world(scene.roads, scene.points, st.time)(view),
                both.look.in_world(scene.roads, scene.points, st.time)(view),
                guide_action(st.car, st.peds, params.route, both.base.vehicle, both.base.params))

    _, st = env.reset(jax.random.key(5), params)
    step = jax.jit(env.step)
    seen = set()
    for i in range(60):
        got, look, guide = map(int, actions(st))
        assert got == min(look, guide)
        seen.add((look, guide))
        _, st, *_ = step(jax.random.key(i), st, jnp.int32(3), params)
    assert len(seen) >= 2


def test_the_guide_cruises_at_the_speed_asked():
    default, _ = dg.make_driver("guide")
    slower, _ = dg.make_driver("guide", guide_fast=6.5)
    assert default.params.fast == GuideParams().fast and slower.params.fast == 6.5
    assert slower.params.replace(fast=default.params.fast) == default.params


def test_a_stall_profile_counts_the_stopped_seconds_by_the_walker_ahead():
    """Hand-made run at 15 FPS, the car at the origin heading +x: 30 frames stopped with a
    walker waiting at the kerb 5 m ahead (and a nearer one 2 m behind, which does not count),
    15 frames driving, 15 frames stopped with the only walker 12 m ahead (beyond 10 m:
    nobody), 6 frames stopped with a walker 3 m ahead on the carriageway."""
    from crowdsim.render import KERB_WAITING, ON_CARRIAGEWAY, STATE_NAMES

    n = 30 + 15 + 15 + 6
    car_xy = np.zeros((n, 2), np.float32)
    yaw = np.zeros(n, np.float32)
    speed = np.zeros(n, np.float32)
    speed[30:45] = 4.0
    ped_xy = np.zeros((n, 2, 2), np.float32)
    ped_xy[:, 1] = (-2.0, 0.0)  # behind the car's centre
    ped_xy[:30, 0] = (5.0, 0.5)
    ped_xy[30:60, 0] = (12.0, 0.0)
    ped_xy[60:, 0] = (3.0, 0.0)
    active = np.ones((n, 2), bool)
    state = np.zeros((n, 2), np.int8)
    state[:30, 0] = KERB_WAITING
    state[60:, 0] = ON_CARRIAGEWAY
    got = dg.stall_profile(car_xy, yaw, speed, ped_xy, active, state, fps=15)
    assert got["seconds"] == pytest.approx(n / 15)
    assert got["stopped_s"] == pytest.approx(51 / 15)
    assert got["longest_stop_s"] == pytest.approx(2.0)
    want = {name: 0.0 for name in STATE_NAMES} | {dg.NOBODY: 1.0}
    want[STATE_NAMES[KERB_WAITING]] = 2.0
    want[STATE_NAMES[ON_CARRIAGEWAY]] = 6 / 15
    assert got["nearest"] == pytest.approx(want)
    # turned to face -x, the walker "behind" is the one ahead, 2 m away, on the sidewalk
    turned = dg.stall_profile(car_xy, yaw + np.pi, speed, ped_xy, active, state, fps=15)
    assert turned["nearest"][STATE_NAMES[0]] == pytest.approx(51 / 15)
