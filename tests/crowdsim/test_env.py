"""The gymnax-style env: spaces, determinism, termination/truncation, auto-reset, outcomes,
trace-once, a generic random-policy rollout, and the N-episode evaluation helper."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import crowdsim
from crowdsim import evaluate as ev
from crowdsim import pedestrians as ped_lib
from crowdsim import vehicle as veh
from crowdsim.env import EnvState
from crowdsim.geometry import to_local

ENV, PARAMS = crowdsim.make("intersection-3way")
SHORT = PARAMS.replace(max_steps_in_episode=jnp.int32(40))
STEP = jax.jit(ENV.step)
STEP_ENV = jax.jit(ENV.step_env)
RESET = jax.jit(ENV.reset)


def _same(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y))
                                      for x, y in zip(la, lb))


def _close(a, b):
    """Equal up to float rounding (two different compiled programs may fuse differently)."""
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        np.allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-6, equal_nan=True)
        for x, y in zip(la, lb))


def _alone(state: EnvState) -> EnvState:
    """The same state with every pedestrian gone for good."""
    none = jnp.zeros_like(state.peds.present)
    return state.replace(peds=state.peds.replace(active=none, present=none))


@jax.jit  # one program rather than one per jnp op
def _with_pedestrian(state: EnvState, local_xy) -> EnvState:
    """Only slot 0, standing at an ego-frame point, stays (everyone else is gone)."""
    st = _alone(state)
    c, s = jnp.cos(st.car.yaw), jnp.sin(st.car.yaw)
    x, y = local_xy
    pos = st.car.pos + jnp.array([c * x - s * y, s * x + c * y])
    peds = ped_lib.relocated(st.peds, st.peds.pos.at[0].set(pos), PARAMS.scene).replace(
        dest=st.peds.dest.at[0].set(pos),
        active=st.peds.active.at[0].set(True), present=st.peds.present.at[0].set(True),
    )
    return st.replace(peds=peds)


def _drive(state, policy, n, params=PARAMS, key=0):
    """Scan `n` steps of step_env (no auto-reset) under `policy(state) -> action`; stacked
    (reward, terminated, truncated, info without observations) and the final state."""

    def body(st, k):
        _, st2, r, te, info = ENV.step_env(k, st, policy(st), params)
        tr = info["truncated"]
        info = {k_: v for k_, v in info.items() if k_ != "final_observation"}
        return st2, (r, te, tr, info)

    return jax.jit(lambda s, ks: jax.lax.scan(body, s, ks))(
        state, jax.random.split(jax.random.key(key), n))


def test_spaces():
    a = ENV.action_space(PARAMS)
    assert a.n == 4 and ENV.num_actions == 4 and a.shape == ()
    samples = jax.jit(jax.vmap(a.sample))(jax.random.split(jax.random.key(0), 200))
    assert set(np.unique(np.asarray(samples))) == {0, 1, 2, 3}
    assert bool(a.contains(jnp.int32(3))) and not bool(a.contains(jnp.int32(4)))
    o = ENV.observation_space(PARAMS)
    assert o.shape == (3, 40, 30) and o.spaces["grid"].shape == (3, 40, 30)
    assert o.spaces["speed"].shape == () and o.dtype == jnp.float32
    obs, _ = RESET(jax.random.key(0), PARAMS)
    contains = jax.jit(o.contains)  # one program rather than one per jnp op
    assert bool(contains(obs)) and bool(contains(jax.jit(o.sample)(jax.random.key(1))))
    bad = np.array(obs.grid)
    bad[2, 0, 0] = 400.0
    assert not bool(contains(obs.replace(grid=bad)))
    assert ENV.name == "crowdsim-intersection-3way"


def test_reset_is_deterministic_in_the_key():
    (o1, s1), (o2, s2) = RESET(jax.random.key(7), PARAMS), RESET(jax.random.key(7), PARAMS)
    assert _same((o1, s1), (o2, s2))
    _, s3 = RESET(jax.random.key(8), PARAMS)
    assert not np.array_equal(np.asarray(s1.peds.pos), np.asarray(s3.peds.pos))
    assert int(s1.time) == 0 and float(s1.car.speed) == 0.0
    np.testing.assert_allclose(np.asarray(s1.car.pos), [1.75, -50.0])
    assert float(o1.speed) == 0.0 and o1.grid.shape == (3, 40, 30)


def test_step_is_deterministic_and_typed():
    _, s = RESET(jax.random.key(1), PARAMS)
    out1 = STEP(jax.random.key(2), s, jnp.int32(3), PARAMS)
    out2 = STEP(jax.random.key(2), s, jnp.int32(3), PARAMS)
    assert _same(out1, out2)
    obs, s2, r, te, tr, info = out1
    assert r.shape == () and r.dtype == jnp.float32
    assert te.dtype == jnp.bool_ and tr.dtype == jnp.bool_ and te.shape == tr.shape == ()
    assert int(s2.time) == 1 and float(obs.speed) == pytest.approx(0.2)  # 3 m/s^2 for 1/15 s
    for k in ev.OUTCOMES + ("final_observation", "done"):
        assert k in info


def test_collision_terminates_and_auto_resets():
    _, s = RESET(jax.random.key(3), PARAMS)
    # a pedestrian 3.0 m ahead of the centre: 0.45 m between its disc and the bumper. At
    # 8 m/s the car covers 0.53 m + in one step and hits it.
    s = _with_pedestrian(s.replace(car=s.car.replace(speed=jnp.float32(8.0))), (3.0, 0.0))
    key = jax.random.key(4)
    obs, s2, r, te, tr, info = STEP(key, s, jnp.int32(3), PARAMS)
    assert bool(te) and not bool(tr) and bool(info["done"])
    assert bool(info["collision"]) and not bool(info["success"]) and not bool(info["goal"])
    assert float(r) == -5.0 and float(info["min_distance_m"]) == 0.0
    assert int(info["episode_length"]) == 1
    assert float(info["crossing_time_s"]) == pytest.approx(1 / 15)
    # auto-reset with the second half of the split key
    o_re, s_re = RESET(jax.random.split(key)[1], PARAMS)
    assert _close((obs, s2), (o_re, s_re))
    # the final observation shows the pedestrian inside the ego footprint
    fin = np.asarray(info["final_observation"].grid)
    assert fin[0, 27:37, 13:17].all() and np.count_nonzero(fin[1]) == 1
    assert float(info["final_observation"].speed) == pytest.approx(8.2)
    # step_env does not reset
    _, s3, _, te3, _ = STEP_ENV(key, s, jnp.int32(3), PARAMS)
    assert bool(te3) and int(s3.time) == 1


def test_goal_terminates_with_success_and_the_free_driving_return():
    _, s = RESET(jax.random.key(5), PARAMS)
    s = _alone(s)
    driver = ev.rule_based_policy()
    st, (r, te, tr, info) = _drive(s, lambda x: driver(None, None, x, PARAMS), 400)
    done = np.asarray(te | tr)
    t = int(np.argmax(done))
    assert done.any() and bool(te[t]) and not bool(tr[t])
    assert bool(info["goal"][t]) and bool(info["success"][t]) and not bool(info["collision"][t])
    assert not done[:t].any()
    # 101 m at a cruise of 8 m/s (it hovers within 0.2 m/s of it), slower through the turn
    assert (101.25 - 0.5) / 8.2 < float(info["crossing_time_s"][t]) < 25.0
    # nobody around: every step is free driving, the return is r1 x metres + r2/v2 x sum(v)
    length = float(PARAMS.route.length_m)
    want = 0.005 * length + 0.005 / 10.0 * float(info["mean_speed"][t]) * (t + 1)
    # (the last step may stop up to 0.5 m short of the end: arrival is within 0.5 m)
    assert float(np.sum(r[: t + 1])) == pytest.approx(want, abs=0.003)
    assert float(info["episode_return"][t]) == pytest.approx(float(np.sum(r[: t + 1])), rel=1e-5)
    assert np.isinf(float(info["min_distance_m"][t]))
    assert np.isnan(float(info["mean_closest_distance_m"][t]))


def test_speeding_is_recorded_and_spoils_success():
    _, s = RESET(jax.random.key(6), PARAMS)
    st, (r, te, tr, info) = _drive(_alone(s), lambda x: jnp.int32(3), 200)
    t = int(np.argmax(np.asarray(te)))
    assert bool(info["goal"][t]) and not bool(info["success"][t]) and bool(info["speeding"][t])
    first = int(np.argmax(np.asarray(info["speeding"])))
    # full throttle: 3 m/s^2, 0.2 m/s per step, so 10 m/s is passed at the 51st step (or the
    # 50th, should float32 sums of 0.2 land a hair above 10); alone, r = r3 exactly then
    assert first in (49, 50) and float(r[first]) == -0.25
    assert np.all(np.asarray(r[:first]) > 0.0)
    assert np.asarray(info["speeding"])[first:t + 1].all()  # it stays recorded


def test_truncation_at_the_time_limit_and_repeated_auto_resets():
    # Braking at the start: the car stays 38 m from the junction, nobody can reach it.
    obs, s = RESET(jax.random.key(9), SHORT)
    counts = {"trunc": 0, "term": 0}
    when = []
    for t in range(95):
        obs, s, r, te, tr, info = STEP(jax.random.key(100 + t), s, jnp.int32(0), SHORT)
        assert not (bool(te) and bool(tr))
        counts["trunc"] += int(tr)
        counts["term"] += int(te)
        if bool(tr):
            when.append(t + 1)
            assert bool(info["timeout"]) and int(info["episode_length"]) == 40
            assert not bool(info["success"]) and float(info["mean_speed"]) == 0.0
            assert int(s.time) == 0  # reset
    assert counts == {"trunc": 2, "term": 0} and when == [40, 80]
    assert int(s.time) == 15


def test_late_pedestrians_appear_every_10_seconds():
    _, s = RESET(jax.random.key(11), PARAMS)
    st, (r, te, tr, info) = _drive(s, lambda x: jnp.int32(0), 149)
    assert not np.asarray(st.peds.active)[30:].any()
    _, st2, *_ = STEP_ENV(jax.random.key(0), st, jnp.int32(0), PARAMS)
    act = np.asarray(st2.peds.active)
    assert act[30:35].all() and not act[35:].any() and int(st2.time) == 150
    # they appear on spawn points of their groups
    pts, n_spawn = np.asarray(PARAMS.scene.points), np.asarray(PARAMS.scene.n_spawn_points)
    group, pos = np.asarray(st2.peds.group), np.asarray(st2.peds.pos)
    for i in range(30, 35):
        g = int(group[i])
        d = np.linalg.norm(pts[g, : n_spawn[g]] - pos[i], axis=1)
        assert d.min() < 1e-5


def test_pedestrians_never_walk_into_a_standing_car_and_leave_at_exits():
    # A long wait at the junction mouth: pedestrians cross around the car, none walks into it.
    _, s = RESET(jax.random.key(12), PARAMS)
    mouth = np.asarray(PARAMS.route.xy)[40]  # 40 m along the path, in the south crosswalk band
    s = s.replace(car=s.car.replace(pos=mouth, seg=np.int32(40)))
    st, (r, te, tr, info) = _drive(s, lambda x: jnp.int32(0), 600)
    assert not np.asarray(info["collision"]).any()
    assert float(info["min_distance_m"][-1]) > 0.2 - 1e-4  # the body clearance
    # standing still is never penalised
    assert np.all(np.asarray(r) >= 0.0)
    # some have left by an exit (those are inactive for good); late ones have come
    left = np.asarray(s.peds.present) & ~np.asarray(st.peds.present)
    assert left.any() and not np.asarray(st.peds.active)[left].any()
    assert np.asarray(st.peds.active)[30:50].any()


def _beside_the_car(dest_local_xy):
    """A standing car, one pedestrian 0.1 m from its left side (inside the 0.2 m avoidance
    margin) walking towards an ego-frame destination."""
    _, s = RESET(jax.random.key(3), PARAMS)
    half_w = 0.5 * PARAMS.sim.vehicle.width_m
    return _walking_to(_with_pedestrian(s, (0.0, half_w + 0.3 + 0.1)), dest_local_xy)


@jax.jit
def _walking_to(st: EnvState, dest_local_xy) -> EnvState:
    """Slot 0 walking at 1.2 m/s towards an ego-frame destination."""
    c, sn = jnp.cos(st.car.yaw), jnp.sin(st.car.yaw)
    x, y = dest_local_xy
    dest = st.car.pos + jnp.array([c * x - sn * y, sn * x + c * y])
    return st.replace(peds=st.peds.replace(dest=st.peds.dest.at[0].set(dest),
                                           speed=st.peds.speed.at[0].set(1.2)))


def test_a_pedestrian_beside_a_standing_car_never_steps_towards_it():
    # Its destination lies through the car: it must not come any closer (an earlier rule let a
    # pedestrian already inside the margin walk on into the car's side).
    st, (_, te, _, info) = _drive(_beside_the_car((0.0, -5.0)), lambda x: jnp.int32(0), 90)
    assert not np.asarray(info["collision"]).any()
    assert float(np.asarray(info["min_distance_m"]).min()) >= 0.1 - 1e-4


def test_a_pedestrian_beside_a_standing_car_may_walk_away():
    st, (_, _, _, info) = _drive(_beside_the_car((0.0, 5.0)), lambda x: jnp.int32(0), 15)
    local = jax.jit(to_local)(np.asarray(st.peds.pos)[0], st.car.pos, st.car.yaw)
    assert float(local[1]) > 1.0 + 0.3 + 0.1 + 0.5  # walked about 1 m further left


def test_jitted_step_traces_once():
    chex.clear_trace_counter()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(key, state, action):
        return ENV.step(key, state, action, SHORT)

    _, s = RESET(jax.random.key(0), SHORT)
    saw_done = False
    for t in range(45):  # crosses one truncation, so one auto-reset
        _, s, _, te, tr, _ = step(jax.random.key(t), s, jnp.int32(t % 4))
        saw_done |= bool(te | tr)
    assert saw_done

    @jax.jit
    @chex.assert_max_traces(n=1)
    def vstep(keys, states, actions):
        return jax.vmap(ENV.step, in_axes=(0, 0, 0, None))(keys, states, actions, SHORT)

    _, ss = jax.vmap(ENV.reset, in_axes=(0, None))(jax.random.split(jax.random.key(1), 4), SHORT)
    for t in range(3):
        _, ss, *_ = vstep(jax.random.split(jax.random.key(t), 4), ss, jnp.full(4, 2, jnp.int32))


def test_generic_gymnax_style_random_rollout():
    """The loop a gymnax/purejaxrl user writes, with nothing crowdsim-specific in it."""
    env, env_params = ENV, SHORT
    n_envs, n_steps = 8, 130

    def rollout(key):
        k_reset, k_run = jax.random.split(key)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(k_reset, n_envs), env_params)

        def body(carry, k):
            obs, state = carry
            k_act, k_step = jax.random.split(k)
            action = jax.vmap(env.action_space(env_params).sample)(
                jax.random.split(k_act, n_envs))
            obs, state, reward, terminated, truncated, info = jax.vmap(
                env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k_step, n_envs), state, action, env_params)
            return (obs, state), (reward, terminated, truncated, obs.speed,
                                  info["final_observation"].grid.sum((1, 2, 3)))

        return jax.lax.scan(body, (obs, state), jax.random.split(k_run, n_steps))

    (obs, state), (rew, term, trunc, speed, fin) = jax.jit(rollout)(jax.random.key(0))
    assert obs.grid.shape == (n_envs, 3, 40, 30) and obs.speed.shape == (n_envs,)
    assert rew.shape == term.shape == (n_steps, n_envs)
    assert np.all(np.isfinite(np.asarray(rew))) and np.all(np.asarray(fin) > 0)
    assert not np.any(np.asarray(term) & np.asarray(trunc))
    dones = np.asarray(term | trunc).sum(0)
    assert np.all(dones >= 3)  # 130 steps of episodes at most 40 steps long
    assert np.all((np.asarray(speed) >= 0) & (np.asarray(speed) <= veh.VehicleParams().max_speed))


def test_town_scenario_runs_the_same_env():
    env, params = crowdsim.make("town", path="A", day="Sat", time="19:00")
    assert int(params.max_steps_in_episode) > 45 * 15 and params.n_slots == 236
    obs, s = jax.jit(env.reset)(jax.random.key(0), params)
    np.testing.assert_allclose(np.asarray(s.car.pos), np.asarray(params.route.xy)[0])
    step = jax.jit(env.step)
    pol = jax.jit(ev.rule_based_policy())
    for t in range(30):
        obs, s, r, te, tr, info = step(jax.random.key(t), s, pol(None, obs, s, params), params)
    assert int(s.time) == 30 and obs.grid.shape == (3, 40, 30) and float(s.car.speed) > 0


def test_evaluate_with_constant_policies():
    brake = ev.evaluate(ENV, SHORT, ev.constant_policy(0), jax.random.key(0), 6, chunk_size=4)
    s = brake.summary()
    assert s["collision_free_pct"] == 100.0 and s["success_pct"] == 0.0
    assert s["timeout_pct"] == 100.0 and s["mean_speed_mps"] == 0.0
    assert np.isnan(s["mean_crossing_time_s"]) and np.all(brake.episode_length == 40)
    # chunking does not change any episode
    again = ev.evaluate(ENV, SHORT, ev.constant_policy(0), jax.random.key(0), 6, chunk_size=6)
    for k in ev.OUTCOMES:
        np.testing.assert_array_equal(getattr(brake, k), getattr(again, k))
    with pytest.raises(ValueError, match="n_episodes"):
        ev.evaluate(ENV, SHORT, ev.constant_policy(0), jax.random.key(0), 0)


def test_evaluate_summary_matches_the_episodes():
    res = ev.evaluate(ENV, PARAMS, ev.rule_based_policy(), jax.random.key(3), 8)
    s = res.summary()
    assert s["episodes"] == 8
    assert s["collision_free_pct"] == pytest.approx(100 * np.mean(~res.collision))
    assert s["success_pct"] == pytest.approx(100 * np.mean(res.success))
    assert np.all(res.success <= (res.goal & ~res.collision & ~res.speeding))
    ends = res.collision.astype(int) + res.timeout + (res.goal & ~res.collision)
    np.testing.assert_array_equal(ends, 1)  # every episode ended one way
    assert np.all(res.min_distance_m <= res.mean_closest_distance_m + 1e-6)
    if res.goal.any():
        assert s["mean_crossing_time_s"] == pytest.approx(res.crossing_time_s[res.goal].mean())


@pytest.mark.parametrize("k,n", [(38, 100), (250, 250), (0, 1000), (996, 1000)])
def test_wilson_intervals_against_the_formula(k, n):
    z = 1.959963984540054  # the 97.5% normal quantile
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    lo, hi = ev.wilson_interval_pct(k, n)
    assert lo == pytest.approx(100 * (centre - half), abs=1e-9)
    assert hi == pytest.approx(100 * (centre + half), abs=1e-9)
    if k == n == 250:
        assert lo < 99.6  # 250 clean episodes cannot show 99.6%
