"""The "progress" training reward and the decision interval (train.shaping)."""

import numpy as np

# --- the "progress" training reward and the decision interval --------------------------------

def _rp():
    from crowdsim.reward import RewardParams

    return RewardParams()


def test_progress_reward_hand_computed():
    from train.shaping import ProgressReward, progress_reward

    pr = ProgressReward(progress_per_m=0.01, time_cost=0.001, goal_bonus=1.0, near_scale=1.0,
                        collision_scale=1.0)
    # columns: prev_speed, prev_slowing, speed, progress_m, d_left, d_right, collided, goal
    rows = [
        (3.0, False, 3.2, 0.2, 25.0, 25.0, False, False),  # free: 0.002 - 0.001 + 0.005*0.32
        (3.0, False, 3.2, 0.2, 5.0, 6.0, False, False),  # near, not within d4: progress only
        (1.0, False, 1.2, 0.1, 0.8, 3.0, False, False),  # within d3 and moving: r6
        (3.0, False, 2.6, 0.2, 1.5, 3.0, False, False),  # first slowing frame within d4: r4
        (3.0, True, 2.6, 0.2, 1.5, 3.0, False, False),  # still slowing: no r4, but v > v1: r7
        (1.4, False, 1.2, 0.1, 1.5, 3.0, False, False),  # slowing from walking pace: 0
        (3.0, False, 3.0, 0.2, 30.0, 30.0, False, True),  # goal: + 1
        (3.0, False, 3.0, 0.0, 0.5, 0.5, True, False),  # collision: r5 only
        (10.0, False, 10.4, 0.7, 25.0, 25.0, False, False),  # speeding: r3 only
        (0.0, False, 0.0, 0.0, 1.5, 1.5, False, False),  # standing near someone: time cost
    ]
    cols = [np.asarray(c) for c in zip(*rows)]
    r, slowing = progress_reward(*cols[:6], cols[6], cols[7], _rp(), pr)
    want = [0.002 - 0.001 + 0.005 * 0.32, 0.002 - 0.001, 0.001 - 0.001 - 1.5,
            0.002 - 0.001 + 0.25, 0.002 - 0.001 - 0.25, 0.001 - 0.001,
            0.002 - 0.001 + 1.0 + 0.005 * 0.3, -5.0, -0.25, -0.001]
    np.testing.assert_allclose(np.asarray(r), want, rtol=1e-5, atol=1e-7)
    # The scales of the shipped recipe: proximity penalties x 0.1, collision x 4.
    scaled = ProgressReward(progress_per_m=0.01, time_cost=0.001, goal_bonus=1.0,
                            near_scale=0.1, collision_scale=4.0)
    r2, _ = progress_reward(*cols[:6], cols[6], cols[7], _rp(), scaled)
    want2 = list(want)
    want2[2], want2[4], want2[7] = -0.15, 0.002 - 0.001 - 0.025, -20.0
    np.testing.assert_allclose(np.asarray(r2), want2, rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(slowing),
                                  [False, False, False, True, True, True, False, False, False,
                                   False])


def test_action_repeat_equals_k_env_steps():
    """One decision with action_repeat 3 plays exactly 3 frames of the env (env reward)."""
    import jax
    import jax.numpy as jnp

    import crowdsim
    from train.shaping import TrainingEnv

    env, params = crowdsim.make("intersection-3way")
    wrapped = TrainingEnv(env, 3, reward="env")
    key = jax.random.key(0)
    _, inner = env.reset(key, params)
    obs_w, state_w = wrapped.reset(key, params)
    total = 0.0
    for i, a in enumerate((3, 3, 3)):
        obs, inner, r, term, trunc, _ = env.step(jax.random.key(i), inner, a, params)
        total += float(r)
    # The action as an int32 array, as a policy gives it (the compiled step is then the one
    # the evaluation tests compile too).
    obs2, state2, r2, term2, trunc2, info = jax.jit(wrapped.step)(
        jax.random.key(7), state_w, jnp.int32(3), params)
    np.testing.assert_allclose(float(r2), total, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(obs2.grid), np.asarray(obs.grid))
    for a, b in zip(jax.tree.leaves(state2.inner), jax.tree.leaves(inner)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)  # jit vs eager
    assert int(state2.inner.time) == 3 and not bool(term2) and not bool(trunc2)
    assert wrapped.num_actions == 4


def test_action_repeat_stops_at_the_end_of_an_episode():
    """An episode that ends inside a decision is not played on; the wrapper auto-resets."""
    import jax

    import crowdsim
    from train.shaping import TrainingEnv

    env, params = crowdsim.make("intersection-3way", episode_s=0.2)  # 3 frames at 15 FPS
    wrapped = TrainingEnv(env, 2, reward="env")
    _, st = wrapped.reset(jax.random.key(0), params)
    step = jax.jit(wrapped.step)
    _, st, _, term, trunc, info = step(jax.random.key(1), st, 3, params)
    assert int(st.inner.time) == 2 and not bool(trunc)
    _, st, _, term, trunc, info = step(jax.random.key(2), st, 3, params)
    # Frame 3 truncates; frame 4 is not played: the info is of frame 3, the state is fresh.
    assert bool(trunc) and not bool(term) and int(info["episode_length"]) == 3
    assert int(st.inner.time) == 0
    assert int(info["final_observation"].grid.shape[0]) == 3


def test_training_env_rejects_bad_arguments():
    import pytest

    import crowdsim
    from train.shaping import TrainingEnv

    env, _ = crowdsim.make("intersection-3way")
    with pytest.raises(ValueError, match="action_repeat"):
        TrainingEnv(env, 0)
    with pytest.raises(ValueError, match="reward"):
        TrainingEnv(env, 2, reward="other")
    with pytest.raises(ValueError, match="env"):
        TrainingEnv(object(), 2)


# --- the "safe" training reward -----------------------------------------------------------------

def _frames(reward_fn, speeds, d, dt=1.0 / 15):
    """Sum of a reward function over frames at constant distance `d` m to a walker; speeds
    f[T+1] m/s (speeds[0] the speed before the first frame). Returns the total."""
    total, carry = 0.0, None
    for prev, v in zip(speeds[:-1], speeds[1:]):
        r, carry = reward_fn(prev, v, 0.5 * (prev + v) * dt, d, carry)
        total += float(r)
    return total


def _safe_fn(sr):
    from train.shaping import safe_reward, slow_down_potential

    rp = _rp()

    def fn(prev, v, progress_m, d, potential):
        if potential is None:  # already beside the walker at `prev`
            potential = slow_down_potential(prev, d, rp, sr)
        return safe_reward(potential, v, progress_m, d, d, False, False, rp, sr)

    return fn


def _progress_fn(pr):
    from train.shaping import progress_reward

    rp = _rp()

    def fn(prev, v, progress_m, d, slowing):
        slowing = False if slowing is None else slowing
        return progress_reward(prev, slowing, v, progress_m, d, d, False, False, rp, pr)

    return fn


def test_safe_reward_cannot_be_farmed_by_alternating_brake_and_throttle():
    """60 frames 1.5 m from a walker: alternating 3 frames of braking (3.0 -> 2.6 m/s) and 3
    of throttle (back to 3.0) earns no more than holding 3.0 m/s. Hand-computed: both pay
    -0.006 - 0.025 per frame (time, r7 x 0.1, always above v1); steady progress 0.1 x 3.0 / 15
    = 0.02 per frame; the alternating car covers less ground, and its slow-down potential
    (-(v - 1.5) / 6) sums to Phi(3.0) - Phi(3.0) = 0 over the 10 cycles."""
    from train.shaping import ProgressReward, SafeReward

    steady = [3.0] * 61
    cycle = [3.0 - 0.4 * k / 3 for k in (1, 2, 3)] + [2.6 + 0.4 * k / 3 for k in (1, 2, 3)]
    alternating = [3.0] + cycle * 10
    assert len(alternating) == 61 and alternating[-1] == 3.0
    sr = SafeReward()
    safe_steady = _frames(_safe_fn(sr), steady, 1.5)
    safe_alt = _frames(_safe_fn(sr), alternating, 1.5)
    np.testing.assert_allclose(safe_steady, 60 * (0.02 - 0.006 - 0.025), rtol=1e-5)
    dist_alt = sum(0.5 * (a + b) / 15 for a, b in zip(alternating[:-1], alternating[1:]))
    np.testing.assert_allclose(safe_alt, 0.1 * dist_alt + 60 * (-0.006 - 0.025), rtol=1e-5)
    assert safe_alt <= safe_steady
    # The "progress" reward pays r4 = 0.25 at each of the 10 slow-downs (in place of r7 x 0.1
    # that frame): it is farmable.
    pr = ProgressReward()
    prog_alt = _frames(_progress_fn(pr), alternating, 1.5)
    prog_steady = _frames(_progress_fn(pr), steady, 1.5)
    np.testing.assert_allclose(prog_alt - prog_steady,
                               10 * (0.25 + 0.025) + 0.1 * (dist_alt - 12.0), rtol=1e-4)
    assert prog_alt > prog_steady + 2.0


def test_safe_reward_hand_computed_and_a_collision_costs_more_than_any_episode():
    import jax.numpy as jnp

    from train.shaping import SafeReward, best_return, safe_reward

    rp = _rp()
    sr = SafeReward(progress_per_m=0.1, time_cost=0.006, goal_bonus=5.0, near_scale=0.1,
                    slow_per_mps=0.2, collision_cost=50.0)
    # prev_potential, speed, progress_m, d, collided, goal -> reward, potential
    rows = [
        (0.0, 3.0, 0.2, 25.0, False, False, 0.02 - 0.006 + 0.005 * 0.3, 0.0),  # free
        (0.0, 3.0, 0.2, 1.5, False, False, 0.02 - 0.006 - 0.025 - 0.3, -0.3),  # walker appears
        (-0.3, 2.0, 0.2, 1.5, False, False, 0.02 - 0.006 - 0.025 + 0.2, -0.1),  # brake: +0.2
        (-0.1, 1.0, 0.1, 0.8, False, False, 0.01 - 0.006 - 0.15 + 0.1, 0.0),  # within d3
        (0.0, 3.0, 0.2, 30.0, False, True, 0.02 - 0.006 + 5.0 + 0.0015, 0.0),  # goal
        (0.0, 3.0, 0.0, 0.5, True, False, -50.0, -0.3),  # collision
        (0.0, 10.4, 0.7, 25.0, False, False, -0.25, 0.0),  # speeding
    ]
    cols = [jnp.asarray(c) for c in zip(*rows)]
    r, pot = safe_reward(cols[0], cols[1], cols[2], cols[3], cols[3], cols[4], cols[5], rp, sr)
    np.testing.assert_allclose(np.asarray(r), np.asarray(cols[6]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pot), np.asarray(cols[7]), rtol=1e-5, atol=1e-6)
    # The bound: 0.1 x 101 m + 5 + 0.2 x (15 - 1.5) m/s.
    np.testing.assert_allclose(best_return(sr, 101.0, 15.0, rp), 10.1 + 5.0 + 2.7)


def test_safe_collision_cost_is_derived_from_the_longest_training_path():
    from train.config import TrainConfig
    from train.dqn import make_env

    env, params = make_env(TrainConfig(reward="safe", collision_margin=3.0))
    length = float(params.scene.route.length_m)
    assert 100.0 < length < 105.0  # the 3-way left turn
    want = 3.0 * (0.1 * length + 5.0 + 0.25 / 1.5 * (15.0 - 1.5))
    np.testing.assert_allclose(env.safe.collision_cost, want, rtol=1e-6)


def test_safe_reward_refuses_an_unbounded_return():
    import pytest

    from train.shaping import SafeReward, best_return

    with pytest.raises(ValueError, match="time_cost"):
        best_return(SafeReward(time_cost=0.001), 100.0, 15.0, _rp())
