"""The look-ahead guide: exact roll-outs of the env, the fastest clear action, never a collision."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import crowdsim
from crowdsim.pedestrians import WalkerParams
from train.lookahead import LookaheadParams, clearance, horizon_frames, lookahead_action

ENV, PARAMS = crowdsim.make("intersection-3way")
LP = LookaheadParams()  # commit 2 decisions of 3 frames; 0.5 m + 0.3 s x speed above 2 m/s
STEP_ENV = jax.jit(ENV.step_env)
CLEARANCE = jax.jit(clearance, static_argnums=(0,))


def _standing_ped_ahead(gap_m, speed_mps):
    """The 3-way env at reset, the car at `speed_mps` on its straight approach, one pedestrian
    standing (speed 0, its destination elsewhere so that it never arrives and leaves) on its
    lane `gap_m` metres in front of the bumper; nobody else."""
    _, st = ENV.reset(jax.random.key(0), PARAMS)
    vp = PARAMS.sim.vehicle
    car = st.car.replace(speed=jnp.float32(speed_mps))
    ahead = 0.5 * vp.length_m + 0.3 + gap_m  # centre to centre (pedestrian radius 0.3 m)
    world = car.pos + ahead * jnp.array([jnp.cos(car.yaw), jnp.sin(car.yaw)])
    only = jnp.zeros_like(st.peds.active).at[0].set(True)
    peds = st.peds.replace(pos=st.peds.pos.at[0].set(world),
                           dest=st.peds.dest.at[0].set(world + 5.0),
                           speed=st.peds.speed.at[0].set(0.0), active=only, present=only)
    return st.replace(car=car, peds=peds)


def _box_gap(local, half_l, half_w):
    """NumPy: distance (m) of points f[P, 2] in the car frame to the car's rectangle."""
    d = np.maximum(np.abs(local) - np.array([half_l, half_w]), 0.0)
    return np.hypot(d[:, 0], d[:, 1])


def _reference_slack(state, action, naive, keep_margin, lp=LP):
    """One roll-out played one env.step_env at a time, slack computed in NumPy: the exact
    roll-out (naive False) or the one with walkers that ignore the car, counting frames in which the
    car moves (naive True); the clearance ahead kept or not (contact only); the speed term
    only within ``lp.corridor_m`` of the car's sides."""
    LP = lp
    vp = PARAMS.sim.vehicle
    heedless = WalkerParams(check_distance_m=0.0, body_clearance_m=0.0)
    params = PARAMS.replace(sim=dataclasses.replace(PARAMS.sim, walkers=heedless)) if naive \
        else PARAMS
    n = horizon_frames(LP, vp, PARAMS.sim.fps)
    step = STEP_ENV
    worst, st = np.inf, state
    for t in range(n):
        a = action if t < LP.commit * LP.action_repeat else 0
        _, st, *_, info = step(jax.random.key(0), st, jnp.int32(a), params)
        c, s = float(np.cos(st.car.yaw)), float(np.sin(st.car.yaw))
        d = np.asarray(st.peds.pos, np.float64) - np.asarray(st.car.pos, np.float64)
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
        gap = _box_gap(local, 0.5 * vp.length_m, 0.5 * vp.width_m) - 0.3
        v = float(st.car.speed)
        in_corridor = np.abs(local[:, 1]) <= 0.5 * vp.width_m + LP.corridor_m
        margin = LP.margin_m + np.where(in_corridor, LP.margin_s * v, 0.0)
        margin = margin if (keep_margin and v > LP.margin_above_mps) else 0.0 * margin
        slack = gap - np.where(local[:, 0] > 0.0, margin, 0.0)
        active = np.asarray(st.peds.active)
        if active.any() and (v > 0.05 or not naive):
            worst = min(worst, float(slack[active].min()))
        if bool(info["goal"]):
            break
    return worst


@pytest.mark.parametrize("model, corridor", [("both", np.inf), ("exact", np.inf),
                                             ("both", 0.3)])
@pytest.mark.parametrize("action", [0, 3])
def test_clearance_matches_a_frame_by_frame_reference(action, model, corridor):
    lp = LP.replace(model=model, corridor_m=corridor)
    _, st = ENV.reset(jax.random.key(11), PARAMS)
    st = st.replace(car=st.car.replace(speed=jnp.float32(6.0)))
    # Run 40 frames of full throttle first so that pedestrians are about, then compare.
    for _ in range(40):
        _, st, *_ = STEP_ENV(jax.random.key(0), st, jnp.int32(3), PARAMS)
    # lp's numbers are traced (one compiled program per model, not per case)
    exact, naive = CLEARANCE(ENV, st, PARAMS, action, lp)
    # "both": contact in the exact roll-out, the clearance in the naive one; "exact": the
    # clearance in the exact roll-out, no naive one (inf).
    want_exact = _reference_slack(st, action, naive=False, keep_margin=model == "exact", lp=lp)
    want_naive = _reference_slack(st, action, True, True, lp) if model == "both" else np.inf
    assert np.isfinite(want_exact)
    np.testing.assert_allclose(float(exact), want_exact, atol=2e-4)
    np.testing.assert_allclose(float(naive), want_naive, atol=2e-4)


@pytest.mark.parametrize("gap_m, speed, want", [
    (25.0, 5.0, 3),  # far ahead: full throttle stops in time with room to spare
    (12.0, 8.0, 2),  # +0.2 stops 3.1 m short; at 8 m/s the cruise speed allows no more
    (9.0, 8.0, 1),  # +0.2 would stop 0.1 m short, inside the clearance; -0.4 leaves 1.9 m
    (7.0, 8.0, 0),  # -0.4 would need 7.1 m: only braking (5.3 m) stops short
    (3.0, 8.0, 0),  # nothing stops in time: equal contact, the first (braking) is taken
])
def test_actions_for_a_pedestrian_standing_in_the_lane(gap_m, speed, want):
    # By hand (brake 6 m/s^2, accel 3 m/s^2 x throttle, 0.4 s committed) at 8 m/s: braking
    # needs 8^2/12 = 5.3 m, -0.4 first 3.0 + 7.04^2/12 = 7.1 m, +0.2 first 3.25 + 8.24^2/12
    # = 8.9 m; the clearance 0.5 m + 0.3 s x speed applies while faster than 2 m/s.
    st = _standing_ped_ahead(gap_m, speed)
    assert int(lookahead_action(ENV, st, PARAMS, LP)) == want


@pytest.mark.parametrize("corridor, want", [(np.inf, 1.0 - 2.3), (2.0, 1.0 - 2.3), (0.3, 0.5)])
def test_speed_term_only_within_the_corridor(corridor, want):
    # A pedestrian standing beside the car, 1 m ahead of its centre, its edge 1 m from the
    # car's side (its centre 1 + 1 + 0.3 = 2.3 m from the axis); the car at 6 m/s. The
    # clearance 0.5 m + 0.3 s x 6 m/s = 2.3 m; outside the corridor only the 0.5 m.
    from train.lookahead import _slack

    st = _standing_ped_ahead(0.0, 6.0)
    c, s = jnp.cos(st.car.yaw), jnp.sin(st.car.yaw)
    lateral = 0.5 * PARAMS.sim.vehicle.width_m + 1.0 + 0.3
    beside = st.car.pos + jnp.array([1.0 * c - lateral * s, 1.0 * s + lateral * c])
    st = st.replace(peds=st.peds.replace(pos=st.peds.pos.at[0].set(beside)))
    got = float(_slack(st, PARAMS, LP.replace(corridor_m=corridor)))
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_creep_caps_the_cruise_speed_near_people():
    # A pedestrian standing 5.4 m from the car's centre (5 m to its left, 2 m ahead): beyond
    # the clearance (3.7 m from the body), so without the cap the car at 5 m/s keeps full
    # throttle; within near_m = 6 m, so with creep 4 m/s it slows.
    st = _standing_ped_ahead(0.0, 5.0)
    vp = PARAMS.sim.vehicle
    c, s = jnp.cos(st.car.yaw), jnp.sin(st.car.yaw)
    beside = st.car.pos + jnp.array([2.0 * c - 5.0 * s, 2.0 * s + 5.0 * c])
    st = st.replace(peds=st.peds.replace(pos=st.peds.pos.at[0].set(beside),
                                         dest=st.peds.dest.at[0].set(beside + 5.0)))
    assert 5.0 - vp.width_m / 2 - 0.3 > LP.margin_m + LP.margin_s * 6.2  # clear
    assert int(lookahead_action(ENV, st, PARAMS, LP)) == 3
    assert int(lookahead_action(ENV, st, PARAMS, LP.replace(creep=4.0))) == 1
    assert int(lookahead_action(ENV, st, PARAMS, LP.replace(creep=5.2))) == 2  # within 0.5


def test_guide_driving_alone_never_collides_and_mostly_arrives():
    from crowdsim.evaluate import evaluate
    from train.shaping import TrainingEnv

    def policy(key, obs, state, params):
        return lookahead_action(ENV, state, params, LP)

    n_decisions = -(-int(PARAMS.max_steps_in_episode) // LP.action_repeat)
    res = evaluate(TrainingEnv(ENV, LP.action_repeat, reward="env"), PARAMS, policy,
                   jax.random.key(123), 24, 24, n_steps=n_decisions)
    assert not res.collision.any()
    assert res.goal.mean() >= 0.75


def test_config_reaches_the_guide_and_the_trainer_stores_its_labels():
    from train.config import TrainConfig
    from train.dqn import lookahead_params, make_env, make_guide, make_train

    cfg = TrainConfig(num_envs=3, total_steps=3, chunk_steps=3, network="light",
                      buffer_size=16, learning_starts=16, batch_size=4, action_repeat=3,
                      eps_start=0.0, eps_end=0.0, guide_kind="lookahead", guide_commit=3,
                      guide_margin_m=1.5, guide_margin_s=0.2, guide_margin_above_mps=0.5,
                      guide_creep_mps=3.0, guide_model="exact", imitation_weight=1.0,
                      guide_corridor_m=0.4)
    lp = lookahead_params(cfg)
    assert (lp.commit, lp.action_repeat, lp.margin_m, lp.margin_s, lp.margin_above_mps,
            lp.creep, lp.model, lp.fast, lp.corridor_m) == (3, 3, 1.5, 0.2, 0.5, 3.0, "exact",
                                                            LP.fast, 0.4)
    tr = make_train(cfg)
    state = jax.jit(tr.init)(jax.random.key(3))
    env, params = make_env(cfg)
    expect = np.asarray(jax.jit(jax.vmap(make_guide(cfg, env), (0, None)))(state.env_state,
                                                                            params))
    after, _ = jax.jit(tr.run_chunk)(state)
    np.testing.assert_array_equal(np.asarray(after.replay.storage.guide_action[:3]), expect)


def test_lookahead_needs_a_crowdsim_env_and_valid_fields():
    from tests.train.toy_env import MatchEnv
    from train.config import TrainConfig
    from train.dqn import make_guide

    with pytest.raises(ValueError, match="guide_kind"):
        make_guide(TrainConfig(guide_kind="lookahead"), MatchEnv())
    for field, bad in (("guide_kind", "psychic"), ("guide_commit", 0), ("guide_margin_m", -1.0),
                       ("guide_margin_s", float("nan")), ("guide_model", "oracle"),
                       ("guide_margin_above_mps", -0.5), ("guide_creep_mps", -4.0),
                       ("guide_corridor_m", -0.1), ("guide_corridor_m", float("nan"))):
        with pytest.raises(ValueError, match=f"{field}: must be .*{bad!r}"):
            TrainConfig(**{field: bad})


def test_teacher_command_line(capsys):
    import json

    from train.teacher import main

    assert main(["--episodes", "6", "--json", "--guide-corridor-m", "0.3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["teacher"]["guide_corridor_m"] == 0.3
    assert out["teacher"]["guide_margin_m"] == 0.1  # the shipped controller's teacher
    assert out["episodes"] == 6 and out["collision_free_pct"] == 100.0  # it never collides
    assert main(["--guide-corridor-m", "-1"]) == 2
    assert "guide_corridor_m: must be >= 0" in capsys.readouterr().err
    assert main(["--episodes", "0"]) == 2
    assert "episodes: must be a positive integer (got 0)" in capsys.readouterr().err
