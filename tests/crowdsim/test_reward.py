"""The conditional reward: every branch of the chart with a hand-computed value."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from crowdsim.reward import RewardParams, bumper_distances, conditional_reward

R = RewardParams()


def _r(collided=False, v=5.0, v_prev=5.0, d_left=20.0, d_right=20.0, progress=0.3):
    return float(
        conditional_reward(
            jnp.asarray(collided), jnp.float32(v), jnp.float32(v_prev), jnp.float32(d_left),
            jnp.float32(d_right), jnp.float32(progress), R,
        )
    )


def test_published_parameters():
    assert (R.d1, R.d2, R.d3, R.d4, R.v1, R.v2) == (7.0, 25.0, 1.0, 2.0, 1.5, 10.0)
    assert (R.r1, R.r2, R.r3, R.r4, R.r5, R.r6, R.r7) == (
        0.005, 0.005, -0.25, 0.25, -5.0, -1.5, -0.25)


def test_branch_1_collision_overrides_everything():
    assert _r(collided=True, v=12.0, d_left=0.0, d_right=0.0) == -5.0
    assert _r(collided=True, v=0.0, d_left=30.0, d_right=30.0) == -5.0


def test_branch_2_speeding():
    assert _r(v=10.5, v_prev=10.4) == -0.25  # far from everyone
    assert _r(v=10.5, v_prev=10.4, d_left=0.5) == -0.25  # and near someone
    assert _r(v=10.0, v_prev=10.0) != -0.25  # at the limit is not over it


def test_branch_3_free_driving():
    # 0.005 * 0.4 m + 0.005 * 6 / 10 = 0.002 + 0.003
    assert _r(v=6.0, d_left=8.0, d_right=7.5, progress=0.4) == pytest.approx(0.005, abs=1e-8)
    # standing still far from everyone: nothing
    assert _r(v=0.0, v_prev=0.0, progress=0.0) == 0.0
    # at 10 m/s for one 1/15 s step: 0.005 * 10/15 + 0.005 = 0.0083333
    assert _r(v=10.0, v_prev=10.0, progress=10 / 15) == pytest.approx(0.0083333, abs=1e-7)


def test_branch_switches_at_d1_on_the_nearer_bumper():
    # Both bumpers must be beyond 7 m: the right one at exactly 7 m is "near" (here: branch 7).
    assert _r(v=1.0, v_prev=1.0, d_left=9.0, d_right=7.0, progress=0.1) == 0.0
    assert _r(v=1.0, v_prev=1.0, d_left=9.0, d_right=7.01, progress=0.1) == pytest.approx(
        0.005 * 0.1 + 0.005 * 0.1, abs=1e-8)


def test_branch_4_dangerously_close_while_moving():
    assert _r(v=0.1, v_prev=0.0, d_left=0.9, d_right=3.0) == -1.5
    assert _r(v=5.0, v_prev=6.0, d_left=3.0, d_right=1.0) == -1.5  # even while braking
    # standing still while somebody walks past within 1 m: branch 7, nothing
    assert _r(v=0.0, v_prev=0.0, d_left=0.9, d_right=3.0) == 0.0
    # stopping within 1 m: branch 5, the braking is rewarded
    assert _r(v=0.0, v_prev=1.6, d_left=0.9, d_right=3.0) == 0.25


def test_branch_5_slowing_down_near_a_pedestrian():
    assert _r(v=4.6, v_prev=5.0, d_left=4.0, d_right=5.0) == 0.25
    assert _r(v=1.0, v_prev=1.6, d_left=1.5, d_right=5.0) == 0.25  # within d4, but braking
    # braking from walking pace does not count (branch 7 instead)
    assert _r(v=1.2, v_prev=1.5, d_left=4.0, d_right=5.0) == 0.0


def test_branch_6_closing_in():
    assert _r(v=3.0, v_prev=3.0, d_left=1.5, d_right=2.5) == -0.25
    assert _r(v=3.2, v_prev=3.0, d_left=2.0, d_right=2.5) == -0.25  # accelerating, d = d4


def test_branch_7_near_but_slow_or_steady():
    assert _r(v=0.0, v_prev=0.0, d_left=3.0, d_right=3.0) == 0.0  # waiting
    assert _r(v=1.5, v_prev=1.5, d_left=1.5, d_right=1.5) == 0.0  # walking pace within d4
    assert _r(v=6.0, v_prev=5.0, d_left=3.0, d_right=6.0, progress=0.4) == 0.0  # beyond d4


def test_batched_under_vmap():
    f = jax.vmap(lambda c, v, d: conditional_reward(c, v, v, d, d, 0.2, R))
    out = f(jnp.array([True, False, False]), jnp.array([1.0, 11.0, 2.0]), jnp.array([5., 5., 9.]))
    np.testing.assert_allclose(out, [-5.0, -0.25, 0.005 * 0.2 + 0.005 * 0.2], atol=1e-8)


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.2])
def test_bumper_distances(yaw):
    # Bumper ends at (2.25, +1) and (2.25, -1) in the ego frame. A pedestrian at (5.25, 5):
    # left 3-4-5 -> 5 m, right sqrt(3^2 + 6^2) = 6.7082 m. One at (2.25, -4): right 3 m,
    # left 5 m. Closest per bumper: left 5 (a tie), right 3. An inactive one on the bumper and
    # a far one (capped at 25 m) change nothing.
    local = np.array([[5.25, 5.0], [2.25, -4.0], [2.25, 1.0], [60.0, 0.0]])
    c, s = np.cos(yaw), np.sin(yaw)
    origin = np.array([10.0, -3.0])
    world = origin + np.stack([c * local[:, 0] - s * local[:, 1],
                               s * local[:, 0] + c * local[:, 1]], 1)
    active = jnp.array([True, True, False, True])
    dl, dr = bumper_distances(jnp.asarray(origin, jnp.float32), jnp.float32(yaw),
                              jnp.asarray(world, jnp.float32), active, 4.5, 2.0, 25.0)
    assert float(dl) == pytest.approx(5.0, abs=1e-4)
    assert float(dr) == pytest.approx(3.0, abs=1e-4)
    dl, dr = bumper_distances(jnp.asarray(origin, jnp.float32), jnp.float32(yaw),
                              jnp.asarray(world, jnp.float32), jnp.array([1, 0, 0, 0], bool),
                              4.5, 2.0, 25.0)
    assert float(dr) == pytest.approx(np.hypot(3.0, 6.0), abs=1e-4)
    dl, dr = bumper_distances(jnp.zeros(2), jnp.float32(yaw), jnp.asarray(world, jnp.float32),
                              jnp.zeros(4, bool), 4.5, 2.0, 25.0)
    assert float(dl) == float(dr) == 25.0  # nobody: the sensing range
