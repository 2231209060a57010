"""A teacher's labels and the large-margin loss that pulls the network towards them (DQfD).

Deep Q-learning from Demonstrations (Hester et al. 2018) adds to the TD loss a supervised
large-margin term: for a transition whose state the teacher labelled with action a_E,

    J_E(Q) = max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E),   l(a_E, a) = margin if a != a_E else 0,

which is 0 exactly when the teacher's action beats every other by at least the margin, and
otherwise pulls it up and the best rival down. The teacher is a privileged driver (it reads the
true state), chosen per world by ``TrainConfig.teacher_in_town`` and
``TrainConfig.teacher_at_intersections`` from: the rule-based time-to-collision driver of the
Monte Carlo runs (:func:`crowdsim.driver.rule_based_action`, "rule"), the creeping guide
(:mod:`train.guide`, "guide"), the cautious teacher ("cautious": in every state the lower
throttle of those two, so it brakes whenever either would), in the town the look-ahead driver
(:mod:`train.lookahead`, "lookahead": the fastest action from which braking stays clear of
every walker in the true world), the lowest throttle of the cautious teacher's and the
look-ahead's ("cautious_lookahead"), the lower throttle of the guide's and the look-ahead's
("guide_lookahead", in either world), or none (label -1, at the intersections). With
``TrainConfig.teacher_weight > 0`` every stored transition carries its label for the state the
decision was taken in, so the labels cover the learner's own states as in DAgger (Ross et al.
2011), not only a demonstrator's. The trained network still sees the grid and its speed only,
and it alone drives.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from crowdsim.driver import DriverInput, RuleDriverParams, rule_based_action


def env_teacher(env_state, env_params, rule: RuleDriverParams | None = None) -> jax.Array:
    """i32[]: the rule driver's action in one intersection or town env state (plain, or
    wrapped by :class:`train.shaping.TrainingEnv`), with the env's route and vehicle."""
    inner = getattr(env_state, "inner", env_state)
    view = DriverInput(car=inner.car, route=env_params.route, peds=inner.peds)
    return rule_based_action(view, rule or RuleDriverParams(), env_params.sim.vehicle)


def env_lookahead(env_state, env_params, hold: int, clear_on_road_only: bool = False
                  ) -> jax.Array:
    """i32[]: :func:`train.lookahead.lookahead_action` in one env state (plain, or wrapped by
    :class:`train.shaping.TrainingEnv`) of a world with `env_params`, its plans holding each
    action `hold` frames (the learner's decision interval), keeping
    :data:`LOOKAHEAD_CLEARANCE_M` from the walkers while the car moves (from those on the
    carriageway only with `clear_on_road_only`)."""
    from train.lookahead import lookahead_action

    inner = getattr(env_state, "inner", env_state)
    scene = env_params.scene
    return lookahead_action(inner.car, inner.peds, scene.route, scene.roads, scene.points,
                            env_params.sim, hold=hold, clearance_m=LOOKAHEAD_CLEARANCE_M,
                            clear_on_road_only=clear_on_road_only, first_frame=inner.time)


# The look-ahead teacher's room to every walker while the car moves (metres): more than the
# 0.2 m a walker keeps from the car body, so that a learner that copies it a little late
# still does not touch anyone.
LOOKAHEAD_CLEARANCE_M = 0.5


def teacher_labels(in_town, rule, guide, in_town_teacher: str, at_intersections: str,
                   lookahead=None):
    """i32[B]: each env's label: where `in_town` (bool[B]) by `in_town_teacher`, elsewhere by
    `at_intersections`, each one of "rule" (`rule`, i32[B], the rule driver's actions),
    "guide" (`guide`, i32[B], the creeping guide's), "cautious" (the lower of the two: actions
    are ordered by throttle, 0 full brake), "lookahead" (`lookahead`, i32[B], the look-ahead
    driver's), "cautious_lookahead" (the lowest of the three), "guide_lookahead" (the lower of
    the guide's and the look-ahead's) or "none" (-1, no label)."""
    def teacher(name):
        if name == "rule":
            return rule
        if name == "guide":
            return guide
        if name == "cautious":
            return jnp.minimum(rule, guide)
        if name == "lookahead":
            return lookahead
        if name == "cautious_lookahead":
            return jnp.minimum(jnp.minimum(rule, guide), lookahead)
        if name == "guide_lookahead":
            return jnp.minimum(guide, lookahead)
        return jnp.full_like(rule, -1)

    return jnp.where(in_town, teacher(in_town_teacher), teacher(at_intersections))


def needs_guide(in_town_teacher: str, at_intersections: str) -> bool:
    """Whether :func:`teacher_labels` reads the creeping guide's actions."""
    return bool({in_town_teacher, at_intersections} & {"guide", "cautious",
                                                        "cautious_lookahead",
                                                        "guide_lookahead"})


def needs_lookahead(in_town_teacher: str, at_intersections: str) -> bool:
    """Whether :func:`teacher_labels` reads the look-ahead driver's actions."""
    return bool({in_town_teacher, at_intersections} & {"lookahead", "cautious_lookahead",
                                                        "guide_lookahead"})


def large_margin_loss(q, teacher_action, margin, weights, faster_scale: float = 1.0
                      ) -> jax.Array:
    """f32[]: the weighted mean over the batch of DQfD's J_E (module docstring), a
    transition without a label (teacher_action -1) counting 0.

    q: f32[B, A] Q-values; teacher_action: i32[B] (-1: no label); margin: float (Q units,
    >= 0); weights: f32[B] (the replay's importance weights, or ones); faster_scale: the
    margin of an action with more throttle than the teacher's (actions are ordered by
    throttle, 0 full brake) is ``faster_scale x margin``: 1 is DQfD's loss, more makes an
    action faster than the teacher's lose by more than a slower one, so that the estimate's
    errors fall on the side of braking.
    """
    n = q.shape[-1]
    labelled = teacher_action >= 0
    a = jnp.maximum(teacher_action, 0)
    faster = jnp.arange(n)[None, :] > a[:, None]
    scale = jnp.where(faster, jnp.asarray(faster_scale, q.dtype), jnp.asarray(1.0, q.dtype))
    penalty = margin * scale * (1.0 - jax.nn.one_hot(a, n, dtype=q.dtype))
    q_teacher = jnp.take_along_axis(q, a[:, None], axis=-1)[:, 0]
    per = jnp.where(labelled, jnp.max(q + penalty, axis=-1) - q_teacher, 0.0)
    return jnp.mean(weights * per)
