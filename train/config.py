"""Training configuration: one frozen dataclass whose defaults are the shipped recipe.

Recipes are JSON files of any subset of the fields (``train/configs/shipped.json``: the shipped
controller's; ``train/configs/paper.json``: the paper's network and hyper-parameters), read by
:func:`load_config`; an unknown or out-of-range field is one ``ValueError`` naming it.

Units: "steps" are env transitions summed over the vectorized envs unless a name says
"iterations" (one step of every env) or "updates" (gradient updates).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from crowdsim.scenarios import SCENARIOS
from train.networks import NETWORKS


@dataclass(frozen=True)
class TrainConfig:
    """Every knob of a training run. The defaults are the shipped recipe
    (``train/configs/shipped.json`` holds the same values); the paper's set-up is
    ``train/configs/paper.json``."""

    # Environment
    scenario: str = "intersection-3way"
    # Mixed-world training (train.worlds): this fraction of the episodes are town traversals
    # (a stretch of town_stretch_m metres of a path, at a day and time drawn uniformly from the
    # experiment's traversals), the rest episodes of `scenario`; 0: `scenario` alone.
    town_fraction: float = 0.0
    town_stretch_m: float = 150.0
    town_pool: int = 256  # distinct (traversal, stretch) worlds drawn for the run
    num_envs: int = 8  # vectorized envs stepped together
    # True: two more grid layers, each pedestrian's offset within its 0.5 m cell
    # (crowdsim.observation.ObsConfig.subcell; not the paper's 3-layer grid).
    obs_subcell: bool = True
    # True: two more layers, each pedestrian's own walking velocity in the ego frame (m/s)
    # (crowdsim.observation.ObsConfig.velocity; not the paper's either).
    obs_velocity: bool = True
    # True: one more layer, the car's own path ahead (crowdsim.observation.ObsConfig.path; not
    # the paper's). Off in the shipped recipe: it trained worse (docs/experiments.md).
    obs_path: bool = False
    # Length of the run and how the host sees it
    total_steps: int = 960_000  # env transitions (decisions), per seed
    chunk_steps: int = 8_000  # transitions per jitted chunk (progress, metrics, checkpoints)
    checkpoint_every_chunks: int = 10  # 0: no checkpoints (and no snapshots to select from)
    # Network and optimiser
    network: str = "small"  # "small", "small_safe", "light" or "paper" (train.networks)
    # The safety critic of the "small_safe" network (train.safety): the discount of its
    # collision probability (per decision), and the greedy rule's threshold on it (the best
    # action among those rated at most this; 1: the plain argmax). Not read by the others.
    critic_gamma: float = 0.9
    critic_threshold: float = 0.2
    optimizer: str = "rmsprop"  # "rmsprop" or "adam"
    learning_rate: float = 2.5e-4
    rmsprop_decay: float = 0.9
    optimizer_eps: float = 1e-7
    max_grad_norm: float = 10.0  # global-norm clipping; 0: none
    loss: str = "huber"  # "huber" or "mse"
    gamma: float = 0.99
    double: bool = True  # False: the plain DQN target (max over the target network)
    # Multi-step targets: the discounted rewards of up to n_step successive decisions of the same
    # env (fewer where its episode ends or the replay no longer or not yet holds them), then
    # gamma^m x the target network's value; 1 is the one-step Double DQN target of the paper.
    n_step: int = 1
    # Replay
    buffer_size: int = 50_000
    learning_starts: int = 750  # transitions in the buffer before the first update
    batch_size: int = 32
    updates_per_iteration: int = 1  # gradient updates per iteration (num_envs transitions)
    prioritized: bool = True  # False: uniform replay (alpha = 0, weights 1)
    per_alpha: float = 0.6
    per_eps: float = 1e-6
    beta_start: float = 0.4  # annealed linearly to beta_end over the run
    beta_end: float = 1.0
    obs_dtype: str = "float16"  # storage dtype of the grids in the buffer
    # What a stored transition keeps of an observation: "grid" (the grid itself) or "compact"
    # (what at most compact_slots pedestrians write into it, train.compact; the grid is
    # rebuilt inside the update).
    replay_obs: str = "grid"
    compact_slots: int = 64
    target_update_every: int = 2000  # updates between copies of the online network
    # Polyak averaging instead of copies: with target_tau > 0 the target network moves
    # target_tau of the way to the online one at every update (target_update_every unused);
    # 0 (the paper's) copies it every target_update_every updates.
    target_tau: float = 0.0
    # Weight averaging (Polyak 1992; for DQN, Nikishin et al. 2018): an exponential moving
    # average of the online network's weights, taken after every update,
    # average += (1 - average_decay) x (online - average), from the starting weights. With
    # average_decay > 0 the snapshots and the exported controller are that average (the
    # online network still acts and learns; its snapshots go to RUN/online/snapshots);
    # 0: off, the online network is exported.
    average_decay: float = 0.0
    # Exploration: epsilon decays linearly from eps_start to eps_end over eps_decay_steps
    # (the paper decays it by 0.99 per episode, reaching 0.05 after ~300 of its 450 episodes,
    # i.e. about two thirds of the run).
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay_steps: int = 400_000
    # Probability that an exploratory action is the creeping guide's (train.guide: privileged,
    # it reads the true car and pedestrians) rather than a uniformly random one; 0: none.
    # The guide only explores: nothing is imitated, and the trained network never sees its input.
    guide_prob: float = 0.8
    # The guide's braking (train.guide.GuideParams): metres kept beyond the stopping distance,
    # and how far ahead (s) it predicts the pedestrians' positions.
    guide_gap_m: float = 1.0
    guide_predict_s: float = 0.5
    # True: the guide does not brake for a walker waiting at the kerb (the walker model holds
    # such a walker there while the car is near, so braking for it only stalls both); it
    # still brakes for every walker on the carriageway. It reaches the learner through the
    # guide's exploratory actions and the teacher's labels that read the guide's.
    guide_yield_kerb: bool = False
    # Learning from a teacher (train.teacher; DQfD's large-margin loss): with teacher_weight
    # > 0 every stored transition carries a privileged driver's action for its state (it
    # reads the true car and pedestrians), and the loss adds teacher_weight x the mean of
    # max_a [Q(s, a) + teacher_margin x (a != teacher's)] - Q(s, teacher's); 0: none (the
    # paper's Double DQN loss alone). The teacher in the town, teacher_in_town: "rule" (the
    # rule-based driver of the Monte Carlo runs), "cautious" (in every state the lower
    # throttle of the rule driver and the creeping guide, train.guide), "lookahead" (the
    # fastest action from which braking stays clear of every walker in the true world,
    # train.lookahead), "cautious_lookahead" (the lowest throttle of those three) or
    # "guide_lookahead" (the lower throttle of the guide and the look-ahead); at the
    # intersections
    # teacher_at_intersections: "guide", "rule" (which collides in about a tenth of the 3-way
    # episodes), "cautious", "guide_lookahead" (the lower throttle of the guide and the
    # look-ahead) or "none" (no label there). The look-ahead keeps
    # train.teacher.LOOKAHEAD_CLEARANCE_M from every walker while the car moves, or with
    # lookahead_clear_on_road_only from those on the carriageway only (a walker waiting at
    # the kerb waits for the car while it is near: a clearance from it stalls both).
    teacher_weight: float = 0.0
    teacher_margin: float = 1.0
    # The margin of an action with more throttle than the teacher's, in units of
    # teacher_margin: 1 is DQfD's loss; more makes the estimate's errors fall on the side of
    # braking (train.teacher.large_margin_loss).
    teacher_faster_margin_scale: float = 1.0
    teacher_in_town: str = "rule"
    teacher_at_intersections: str = "guide"
    lookahead_clear_on_road_only: bool = False
    # The look-ahead teacher's plans hold each action at least this many frames before they
    # brake (0: the decision interval, action_repeat): with 2 x action_repeat its actions stay
    # safe for a learner that copies them one decision late.
    lookahead_reaction_frames: int = 0
    # Decisions and the reward the learner sees (train.shaping.TrainingEnv). One decision
    # (one transition, one "env step" below) spans action_repeat frames of the 15 FPS
    # simulator. reward: "progress" (train.shaping.ProgressReward), "safe"
    # (train.shaping.SafeReward: potential-based slow-down term, a collision priced above any
    # episode's return) or "env" (the env's reward, crowdsim.reward's reading of the chart).
    action_repeat: int = 3
    reward: str = "progress"
    progress_per_m: float = 0.1  # "progress": reward per metre advanced along the path
    time_cost: float = 0.006  # "progress": cost per frame
    finish_bonus: float = 5.0  # "progress": paid when the path is completed
    near_penalty_scale: float = 0.1  # "progress": multiplies r6 and r7 (proximity, per frame)
    collision_scale: float = 1.0  # "progress": multiplies r5 (collision)
    # "safe": a collision costs this many times the best return any training episode can
    # reach (train.shaping.best_return on the longest training path).
    collision_margin: float = 2.0
    # A constrained objective (Lagrangian): with collision_rate_target > 0 the learner's
    # targets charge every collision another collision_multiplier x the best return (reward
    # "safe": train.shaping.best_return; other rewards: x 1) on top of the stored reward's
    # own price. The multiplier starts at 0 and after every chunk takes one step of dual
    # ascent, lagrange_lr x (the fraction of the chunk's episodes that ended in a collision -
    # collision_rate_target), kept in [0, lagrange_max]. 0: the fixed price alone.
    collision_rate_target: float = 0.0
    lagrange_lr: float = 10.0
    lagrange_max: float = 18.0
    # True: the network's Q-values live in the space of R2D2's invertible value rescaling
    # (train.dqn.value_rescale), so that a Huber loss of delta 1 carries returns of hundreds
    # (a large collision_margin); the greedy actions are the same argmax.
    value_rescale: bool = False
    # Start from a trained controller (its .msgpack path; "" starts from random weights): its
    # network becomes every seed's online and target network, with a fresh optimiser.
    init_controller: str = ""
    # Seeds
    seed: int = 0
    num_seeds: int = 3  # agents trained at once (vmap)

    def __post_init__(self):
        validate(self)

    @property
    def iterations_per_chunk(self) -> int:
        return self.chunk_steps // self.num_envs

    @property
    def num_chunks(self) -> int:
        return self.total_steps // self.chunk_steps

    @property
    def total_iterations(self) -> int:
        return self.num_chunks * self.iterations_per_chunk

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n"


def _positive_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x >= 1


def validate(c: TrainConfig) -> None:
    """Raise one ValueError naming the first bad field and its value."""
    checks: list[tuple[str, bool, str]] = [
        ("scenario", c.scenario in SCENARIOS, f"one of {list(SCENARIOS)}"),
        ("network", c.network in NETWORKS, f"one of {list(NETWORKS)}"),
        ("optimizer", c.optimizer in ("rmsprop", "adam"), "'rmsprop' or 'adam'"),
        ("loss", c.loss in ("huber", "mse"), "'huber' or 'mse'"),
        ("obs_dtype", c.obs_dtype in ("float16", "float32"), "'float16' or 'float32'"),
        ("replay_obs", c.replay_obs in ("grid", "compact"), "'grid' or 'compact'"),
        ("reward", c.reward in ("progress", "safe", "env"), "'progress', 'safe' or 'env'"),
        ("teacher_in_town",
         c.teacher_in_town in ("rule", "cautious", "lookahead", "cautious_lookahead",
                               "guide_lookahead"),
         "'rule', 'cautious', 'lookahead', 'cautious_lookahead' or 'guide_lookahead'"),
        ("teacher_at_intersections",
         c.teacher_at_intersections in ("guide", "rule", "cautious", "guide_lookahead",
                                        "none"),
         "'guide', 'rule', 'cautious', 'guide_lookahead' or 'none'"),
        ("obs_subcell", isinstance(c.obs_subcell, bool), "True or False"),
        ("obs_velocity", isinstance(c.obs_velocity, bool), "True or False"),
        ("obs_path", isinstance(c.obs_path, bool), "True or False"),
        ("double", isinstance(c.double, bool), "True or False"),
        ("prioritized", isinstance(c.prioritized, bool), "True or False"),
        ("value_rescale", isinstance(c.value_rescale, bool), "True or False"),
        ("guide_yield_kerb", isinstance(c.guide_yield_kerb, bool), "True or False"),
        ("lookahead_clear_on_road_only", isinstance(c.lookahead_clear_on_road_only, bool),
         "True or False"),
    ]
    for name in ("num_envs", "total_steps", "chunk_steps", "buffer_size", "batch_size",
                 "updates_per_iteration", "target_update_every", "num_seeds", "action_repeat",
                 "compact_slots", "town_pool", "n_step"):
        checks.append((name, _positive_int(getattr(c, name)), "a positive integer"))
    for name in ("learning_starts", "eps_decay_steps", "checkpoint_every_chunks", "seed",
                 "lookahead_reaction_frames"):
        v = getattr(c, name)
        checks.append((name, isinstance(v, int) and not isinstance(v, bool) and v >= 0,
                       "a non-negative integer"))

    def finite(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    checks += [
        ("learning_rate", finite(c.learning_rate) and c.learning_rate > 0, "> 0"),
        ("rmsprop_decay", finite(c.rmsprop_decay) and 0 <= c.rmsprop_decay < 1, "in [0, 1)"),
        ("optimizer_eps", finite(c.optimizer_eps) and c.optimizer_eps > 0, "> 0"),
        ("max_grad_norm", finite(c.max_grad_norm) and c.max_grad_norm >= 0, ">= 0"),
        ("gamma", finite(c.gamma) and 0 <= c.gamma <= 1, "in [0, 1]"),
        ("target_tau", finite(c.target_tau) and 0 <= c.target_tau <= 1, "in [0, 1]"),
        ("average_decay", finite(c.average_decay) and 0 <= c.average_decay < 1, "in [0, 1)"),
        ("per_alpha", finite(c.per_alpha) and c.per_alpha >= 0, ">= 0"),
        ("per_eps", finite(c.per_eps) and c.per_eps > 0, "> 0"),
        ("beta_start", finite(c.beta_start) and 0 <= c.beta_start <= 1, "in [0, 1]"),
        ("beta_end", finite(c.beta_end) and 0 <= c.beta_end <= 1, "in [0, 1]"),
        ("eps_start", finite(c.eps_start) and 0 <= c.eps_start <= 1, "in [0, 1]"),
        ("eps_end", finite(c.eps_end) and 0 <= c.eps_end <= 1, "in [0, 1]"),
        ("guide_prob", finite(c.guide_prob) and 0 <= c.guide_prob <= 1, "in [0, 1]"),
        ("guide_gap_m", finite(c.guide_gap_m) and c.guide_gap_m >= 0, ">= 0"),
        ("guide_predict_s", finite(c.guide_predict_s) and c.guide_predict_s >= 0, ">= 0"),
        ("teacher_weight", finite(c.teacher_weight) and c.teacher_weight >= 0, ">= 0"),
        ("teacher_margin", finite(c.teacher_margin) and c.teacher_margin >= 0, ">= 0"),
        ("teacher_faster_margin_scale",
         finite(c.teacher_faster_margin_scale) and c.teacher_faster_margin_scale >= 1, ">= 1"),
        ("progress_per_m", finite(c.progress_per_m), "a finite number"),
        ("time_cost", finite(c.time_cost), "a finite number"),
        ("finish_bonus", finite(c.finish_bonus), "a finite number"),
        ("near_penalty_scale", finite(c.near_penalty_scale), "a finite number"),
        ("collision_scale", finite(c.collision_scale), "a finite number"),
        ("town_fraction", finite(c.town_fraction) and 0 <= c.town_fraction <= 1, "in [0, 1]"),
        ("town_stretch_m", finite(c.town_stretch_m) and c.town_stretch_m >= 20, ">= 20 m"),
        ("collision_margin", finite(c.collision_margin) and c.collision_margin > 1, "> 1"),
        ("collision_rate_target",
         finite(c.collision_rate_target) and 0 <= c.collision_rate_target < 1, "in [0, 1)"),
        ("lagrange_lr", finite(c.lagrange_lr) and c.lagrange_lr >= 0, ">= 0"),
        ("lagrange_max", finite(c.lagrange_max) and c.lagrange_max >= 0, ">= 0"),
        ("critic_gamma", finite(c.critic_gamma) and 0 <= c.critic_gamma < 1, "in [0, 1)"),
        ("critic_threshold", finite(c.critic_threshold) and 0 < c.critic_threshold <= 1,
         "in (0, 1]"),
    ]
    for name, ok, what in checks:
        if not ok:
            raise ValueError(f"{name}: must be {what} (got {getattr(c, name)!r})")
    # Relations between fields (only meaningful once each field is valid on its own).
    relations = [
        ("chunk_steps", c.chunk_steps % c.num_envs == 0,
         f"a multiple of num_envs = {c.num_envs}"),
        ("total_steps", c.total_steps % c.chunk_steps == 0,
         f"a multiple of chunk_steps = {c.chunk_steps}"),
        ("buffer_size", c.buffer_size >= c.num_envs, f">= num_envs = {c.num_envs}"),
        ("learning_starts", c.learning_starts <= c.buffer_size,
         f"<= buffer_size = {c.buffer_size}"),
        # an env's next transition is num_envs slots further on, also across the ring's end
        ("buffer_size", c.n_step == 1 or c.buffer_size % c.num_envs == 0,
         f"a multiple of num_envs = {c.num_envs} with n_step > 1"),
        ("n_step", c.n_step == 1 or c.network != "small_safe",
         "1 with the safety critic (its target is one-step)"),
        ("teacher_at_intersections", c.teacher_weight == 0
         or c.teacher_at_intersections != "none" or c.town_fraction > 0,
         "'guide', 'rule' or 'cautious' without town episodes (town_fraction 0)"),
    ]
    for name, ok, what in relations:
        if not ok:
            raise ValueError(f"{name}: must be {what} (got {getattr(c, name)!r})")


def parse_value(field: dataclasses.Field, text: str):
    """A command-line string turned into the field's type (bool: true/false/1/0)."""
    kind = field.type if isinstance(field.type, str) else field.type.__name__
    try:
        if kind == "bool":
            low = text.lower()
            if low not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError(text)
            return low in ("true", "1", "yes")
        if kind == "int":
            return int(text.replace("_", ""))
        if kind == "float":
            return float(text)
    except ValueError:
        raise ValueError(f"{field.name}: cannot read {text!r} as {kind}") from None
    return text


def load_config(path: str | Path | None = None, overrides: dict[str, str] | None = None,
                base: TrainConfig | None = None, option: str = "config") -> TrainConfig:
    """A config from a JSON file (any subset of fields) and string overrides (``name -> text``).

    ValueError names the field, or `option` (the command-line option that gave the file) and
    the file when the file itself cannot be read or is not a JSON object."""
    values: dict[str, Any] = {} if base is None else base.to_dict()
    known = {f.name: f for f in fields(TrainConfig)}
    if path is not None:
        try:
            data = json.loads(Path(path).read_text())
        except OSError as e:
            raise ValueError(f"{option}: {str(path)!r} cannot be read ({e.strerror})") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{option}: {str(path)!r} is not valid JSON ({e})") from None
        if not isinstance(data, dict):
            raise ValueError(f"{option}: {str(path)!r} must hold a JSON object "
                             f"(got {type(data).__name__})")
        for k, v in data.items():
            if k not in known:
                raise ValueError(f"{k}: unknown config field (in {path})")
            values[k] = v
    for k, text in (overrides or {}).items():
        if k not in known:
            raise ValueError(f"{k}: unknown config field")
        values[k] = parse_value(known[k], text)
    return TrainConfig(**values)
