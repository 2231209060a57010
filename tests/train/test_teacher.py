"""The teacher's labels (the rule driver on the true state) and DQfD's large-margin loss."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdsim.driver import (
    ACCELERATE_2,
    FULL_BRAKE,
    DriverInput,
    RuleDriverParams,
    rule_based_action,
)
from tests.train.test_guide import _state_with_ped
from train.teacher import (
    env_teacher,
    large_margin_loss,
    needs_guide,
    needs_lookahead,
    teacher_labels,
)


def test_large_margin_loss_by_hand():
    q = jnp.array([[1.0, 2.0, 0.5, 0.0],  # teacher 0: max(1, 3, 1.5, 1) - 1 = 2
                   [1.0, 2.0, 0.5, 0.0],  # teacher 1: max(2, 2, 1.5, 1) - 2 = 0
                   [0.0, 0.0, 0.0, 0.3]])  # teacher 3, ahead by less than 1: 1 - 0.3 = 0.7
    a = jnp.array([0, 1, 3])
    w = jnp.array([0.5, 1.0, 2.0])
    np.testing.assert_allclose(float(large_margin_loss(q, a, 1.0, w)),
                               (0.5 * 2.0 + 0.0 + 2.0 * 0.7) / 3, rtol=1e-6)
    # A transition without a label (-1) counts 0, in the mean over the whole batch.
    np.testing.assert_allclose(float(large_margin_loss(q, jnp.array([0, -1, -1]), 1.0, w)),
                               0.5 * 2.0 / 3, rtol=1e-6)
    # No margin: zero wherever the teacher's action is (one of) the greedy ones.
    np.testing.assert_allclose(float(large_margin_loss(q, a, 0.0, jnp.ones(3))),
                               (1.0 + 0.0 + 0.0) / 3, rtol=1e-6)
    # Faster actions than the teacher's lose by 3 margins: teacher 0: max(1, 5, 3.5, 3) - 1
    # = 4; teacher 1: max(2, 2, 3.5, 3) - 2 = 1.5; teacher 3 has none faster: 0.7 as before.
    np.testing.assert_allclose(float(large_margin_loss(q, a, 1.0, w, faster_scale=3.0)),
                               (0.5 * 4.0 + 1.5 + 2.0 * 0.7) / 3, rtol=1e-6)


@settings(max_examples=60, deadline=None)
@given(q=st.lists(st.lists(st.floats(-50, 50, width=32), min_size=4, max_size=4),
                  min_size=1, max_size=6),
       data=st.data(), margin=st.floats(0.0, 5.0, width=32),
       faster_scale=st.sampled_from([1.0, 2.5]))
def test_large_margin_loss_matches_numpy(q, data, margin, faster_scale):
    q = np.asarray(q, np.float32)
    a = np.asarray(data.draw(st.lists(st.integers(0, 3), min_size=len(q), max_size=len(q))))
    w = np.asarray(data.draw(st.lists(st.floats(0.0, 2.0, width=32), min_size=len(q),
                                      max_size=len(q))), np.float32)
    per = np.empty(len(q))
    for b in range(len(q)):
        rivals = [q[b, k] + margin * (faster_scale if k > a[b] else 1.0)
                  for k in range(4) if k != a[b]]
        per[b] = max(q[b, a[b]], *rivals) - q[b, a[b]]
    got = float(large_margin_loss(jnp.asarray(q), jnp.asarray(a), margin, jnp.asarray(w),
                                  faster_scale))
    np.testing.assert_allclose(got, np.mean(w * per), rtol=1e-5, atol=1e-4)
    assert (per >= 0).all()  # zero exactly where the teacher's action leads by the margin
    if faster_scale != 1.0:
        return
    lead = np.array([q[b, a[b]] - max(q[b, k] for k in range(4) if k != a[b])
                     for b in range(len(q))])
    # away from a tie of the lead and the margin (where float32's rounding of q + margin
    # decides: q 1.0 plus a margin of 2.2e-16 rounds to 1.0)
    clear = np.abs(lead.astype(np.float64) - margin) > 1e-4 * (1.0 + np.abs(q).max(axis=1))
    np.testing.assert_array_equal((per == 0)[clear], (lead >= margin)[clear])


def test_teacher_labels_by_world():
    in_town = jnp.array([True, False, True, False])
    rule, guide = jnp.array([0, 1, 2, 3]), jnp.array([3, 3, 3, 0])
    assert teacher_labels(in_town, rule, guide, "rule", "guide").tolist() == [0, 3, 2, 0]
    assert teacher_labels(in_town, rule, guide, "rule", "rule").tolist() == [0, 1, 2, 3]
    assert teacher_labels(in_town, rule, None, "rule", "none").tolist() == [0, -1, 2, -1]
    # the cautious teacher: the lower throttle of the two, by hand
    assert teacher_labels(in_town, rule, guide, "cautious", "cautious").tolist() == [0, 1, 2, 0]
    assert teacher_labels(in_town, rule, guide, "cautious", "none").tolist() == [0, -1, 2, -1]
    assert teacher_labels(in_town, rule, guide, "rule", "cautious").tolist() == [0, 1, 2, 0]
    assert not needs_guide("rule", "rule") and not needs_guide("rule", "none")
    assert needs_guide("rule", "guide") and needs_guide("cautious", "none")
    # the look-ahead driver's labels, and the lowest of the three
    look = jnp.array([1, 0, 3, 2])
    assert teacher_labels(in_town, rule, guide, "lookahead", "none", look).tolist() == [
        1, -1, 3, -1]
    assert teacher_labels(in_town, rule, guide, "cautious_lookahead", "guide",
                          look).tolist() == [0, 3, 2, 0]
    assert teacher_labels(in_town, jnp.array([3, 3, 3, 3]), guide, "cautious_lookahead",
                          "none", look).tolist() == [1, -1, 3, -1]
    assert needs_guide("cautious_lookahead", "none") and not needs_guide("lookahead", "none")
    assert needs_lookahead("cautious_lookahead", "none") and needs_lookahead("rule", "lookahead")
    assert not needs_lookahead("cautious", "guide")
    # at the intersections, the lower throttle of the guide's and the look-ahead's
    assert teacher_labels(in_town, rule, guide, "cautious_lookahead", "guide_lookahead",
                          look).tolist() == [0, 0, 2, 0]
    assert needs_guide("rule", "guide_lookahead") and needs_lookahead("rule", "guide_lookahead")


teacher_jit = jax.jit(env_teacher)


def test_the_teacher_brakes_for_a_walker_ahead_and_drives_on_else():
    # In the corridor 4 m ahead at 3 m/s: within the rule's 2 s time to collision, brake.
    st_ahead, params = _state_with_ped((4.0, 0.0), 3.0)
    assert int(teacher_jit(st_ahead, params)) == FULL_BRAKE
    # Nobody in the way, well below the cruise speed: accelerate.
    st_clear, params = _state_with_ped((0.0, 40.0), 2.0)
    assert int(teacher_jit(st_clear, params)) == ACCELERATE_2


def test_mixed_world_labels_are_the_rule_driver_in_each_envs_own_world():
    """The trainer's teacher on a batch of mixed-world states equals the rule driver applied
    env by env, with the route and vehicle of the world that env's episode is in."""
    import crowdsim
    from crowdsim.observation import ObsConfig
    from train.config import TrainConfig
    from train.dqn import in_its_world, make_env

    base, base_params = crowdsim.make("intersection-3way",
                                      obs=ObsConfig(subcell=True, velocity=True))
    cfg = TrainConfig(reward="safe", town_fraction=0.5, town_pool=3, town_stretch_m=60.0)
    env, pool = make_env(cfg, base, base_params)
    _, states = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.key(5), 8),
                                                       pool)
    labels = np.asarray(jax.jit(jax.vmap(in_its_world(env, env_teacher), (0, None)))(states,
                                                                                      pool))
    worlds = np.asarray(states.world)
    assert len(set(worlds.tolist()) - {0}) >= 1  # some of the envs are in the town
    vehicle = base_params.sim.vehicle  # static, the same in every world
    one_rule = jax.jit(lambda car, peds, route: rule_based_action(
        DriverInput(car=car, route=route, peds=peds), RuleDriverParams(), vehicle))
    for i in range(len(worlds)):
        one = jax.tree.map(lambda x, i=i: x[i], states.inner.inner)
        world = pool.world(jnp.int32(worlds[i]))
        assert world.sim.vehicle == vehicle
        assert int(one_rule(one.car, one.peds, world.route)) == labels[i]


def test_the_cautious_teacher_takes_the_lower_throttle_of_rule_driver_and_guide():
    """A walker 3 m to the side, 2 m ahead, the car at 6 m/s: outside both drivers' corridors,
    so the rule driver speeds up to its 8 m/s cruise while the guide, with somebody within its
    6 m, creeps at 4 m/s (decelerates); the cautious teacher decelerates. A walker 4 m ahead at
    3 m/s: all three brake."""
    from tests.train.test_guide import guide_jit
    from train.diagnose import make_driver

    cautious, _ = make_driver("cautious")
    for offset, speed, rule_a, guide_a in (((2.0, 3.0), 6.0, ACCELERATE_2, 1),
                                           ((4.0, 0.0), 3.0, FULL_BRAKE, FULL_BRAKE)):
        st_, params = _state_with_ped(offset, speed)
        assert int(teacher_jit(st_, params)) == rule_a
        assert int(guide_jit(st_, params, cautious.params)) == guide_a
        view = DriverInput(car=st_.car, route=params.route, peds=st_.peds)
        assert int(jax.jit(cautious.__call__)(view)) == min(rule_a, guide_a)
