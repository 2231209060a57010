"""Training configuration: one frozen dataclass; defaults are the paper's set-up where it gives one.

The shipped controller's own values are its ``"config"`` in ``train/data/controller.json``.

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
    """Every knob of a training run (defaults: the paper's where it gives one)."""

    # Environment
    scenario: str = "intersection-3way"
    num_envs: int = 8  # vectorized envs stepped together
    # True: the grid has two more layers, each pedestrian's offset within its 0.5 m cell
    # (crowdsim.observation.ObsConfig.subcell; not the paper's 3-layer grid).
    obs_subcell: bool = False
    # True: two more layers, each pedestrian's own walking velocity in the ego frame (m/s)
    # (crowdsim.observation.ObsConfig.velocity; not the paper's either).
    obs_velocity: bool = False
    # Length of the run and how the host sees it
    total_steps: int = 300_000  # env transitions (the paper: 450 episodes, about 200k-300k)
    chunk_steps: int = 10_000  # transitions per jitted chunk (progress, metrics, checkpoints)
    checkpoint_every_chunks: int = 1  # 0: no checkpoints
    # Network and optimiser
    network: str = "paper"  # "paper" or "light" (train.networks)
    optimizer: str = "rmsprop"  # "rmsprop" or "adam"
    learning_rate: float = 2.5e-4
    learning_rate_end: float = 0.0  # > 0: linear decay to this over the run; 0: constant
    rmsprop_decay: float = 0.9
    optimizer_eps: float = 1e-7
    max_grad_norm: float = 10.0  # global-norm clipping; 0: none
    loss: str = "huber"  # "huber" or "mse"
    gamma: float = 0.95
    double: bool = True  # False: the plain DQN target (max over the target network)
    # Replay
    buffer_size: int = 10_000
    learning_starts: int = 750  # transitions in the buffer before the first update
    batch_size: int = 32
    updates_per_iteration: int = 1  # gradient updates per iteration (num_envs transitions)
    prioritized: bool = True  # False: uniform replay (alpha = 0, weights 1)
    per_alpha: float = 0.6
    per_eps: float = 1e-6
    beta_start: float = 0.4  # annealed linearly to beta_end over the run
    beta_end: float = 1.0
    obs_dtype: str = "float16"  # storage dtype of the grids in the buffer
    # Target network: every `target_update_every` updates, target <- tau online + (1-tau) target
    target_update_every: int = 5000
    tau: float = 1.0
    # Exploration: epsilon decays linearly from eps_start to eps_end over eps_decay_steps
    # (the paper decays it by 0.99 per episode, reaching 0.05 after ~300 of its 450 episodes,
    # i.e. about two thirds of the run).
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay_steps: int = 200_000
    # Probabilities of the four actions in an exploratory step, as "p0,p1,p2,p3" ("" =
    # uniform, the paper's). Uniform throttles brake on average (-6/-2.4/+0.6/+3 m/s^2), so a
    # random driver hardly leaves the start and never sees the goal; e.g. "0.1,0.2,0.3,0.4"
    # drifts at +0.3 m/s^2.
    explore_probs: str = ""
    # Probability that an exploratory action is the privileged guide's (guide_kind: it reads the
    # true car and pedestrians) rather than a random one; 0: none.
    guide_prob: float = 0.0
    # Which guide: "creep" (train.guide, reads positions and velocities) or "lookahead"
    # (train.lookahead: plays the deterministic env forward, then takes the fastest action
    # after which a full brake still keeps clear). For "lookahead" (train.lookahead's
    # LookaheadParams): decisions an action is held before its roll-out brakes, metres plus
    # seconds of speed kept from anybody ahead while moving, and the roll-out model. A grid
    # learner follows a teacher that keeps a clearance at every speed (margin_above_mps 0) and
    # creeps near pedestrians (creep > 0) best; the shipped controller's teacher: margin_m 0.1,
    # margin_s 0.4 within corridor_m 0.3, margin_above_mps 0, creep 4 (train.lookahead).
    guide_kind: str = "creep"
    guide_commit: int = 2
    guide_margin_m: float = 0.5
    guide_margin_s: float = 0.3
    guide_margin_above_mps: float = 2.0  # the clearance applies above this speed (m/s)
    # the speed term only for pedestrians within this many metres of the car's sides (inf: all)
    guide_corridor_m: float = math.inf
    guide_creep_mps: float = 0.0  # > 0: no faster than this with somebody near (0: no cap)
    guide_model: str = "both"
    # The guide's braking (train.guide.GuideParams): metres kept beyond the stopping distance,
    # and how far ahead (s) it predicts the pedestrians' positions.
    guide_gap_m: float = 1.0
    guide_predict_s: float = 0.5
    # Large-margin imitation of the guide (train.dqn.margin_loss, DQfD's J_E, on the guide's
    # action labelled on every stored state, the learner's own included, as in DAgger): its
    # weight against the TD loss (0: none), the margin (Q units), and the env steps over which
    # the weight decays linearly to 0 (0: it stays) so that the TD loss can improve on the guide.
    imitation_weight: float = 0.0
    imitation_margin: float = 0.8
    imitation_decay_steps: int = 0
    imitation_brake_weight: float = 1.0  # multiplies the loss where the guide brakes fully
    # Train behind the observation-only shield (train.shield; needs obs_subcell and
    # obs_velocity, the 7-layer grid it reads): every action played in the env is the shield's
    # answer to the learner's or exploration's choice (stored as the action taken), and the
    # exported controllers carry the shield. Its look-ahead: metres plus seconds of speed kept
    # from anybody ahead above shield_margin_above_mps, no faster than shield_creep_mps near
    # anybody when it overrides (0: no cap). Its roll-outs use the look-ahead's default model
    # "both" (train.dqn.shield_of); the defaults are the clearance and creep of the shipped
    # controller's shield, whose model is "exact" (train/data/controller.json).
    shield: bool = False
    shield_margin_m: float = 0.1
    shield_margin_s: float = 0.1
    shield_margin_above_mps: float = 0.0
    shield_creep_mps: float = 4.0
    # The learner's action rule when it acts (not its targets, which stay Double DQN's argmax):
    # the fastest action whose Q-value is within this of the best (train.controller
    # .fastest_within; 0: greedy). Exported controllers carry it as "q_tolerance".
    act_q_tolerance: float = 0.0
    # Decisions and the reward the learner sees (train.shaping.TrainingEnv). With
    # action_repeat k > 1 one decision (one transition, one "env step" below) spans k frames of
    # the 15 FPS simulator. reward: "progress" (train.shaping.ProgressReward: progress pays
    # everywhere, finishing pays, time costs, r4 once per slow-down) or "env" (the env's
    # reward, crowdsim.reward's reading of the published chart: it pays r4 at every slow-down
    # near a pedestrian and charges nothing for standing still, see train.shaping).
    action_repeat: int = 1
    reward: str = "progress"
    # (the shipped controller's run: these five defaults, but time_cost 0.006;
    # train/data/controller.json)
    progress_per_m: float = 0.1  # "progress": reward per metre advanced along the path
    time_cost: float = 0.002  # "progress": cost per frame
    finish_bonus: float = 5.0  # "progress": paid when the path is completed
    near_penalty_scale: float = 0.1  # "progress": multiplies r6 and r7 (proximity, per frame)
    collision_scale: float = 1.0  # "progress": multiplies r5 (collision)
    # Further training-side reward changes (train.shaping); 1.0 and 0.0 keep the env's reward.
    slowdown_reward_scale: float = 1.0  # multiplies r4 (+0.25 for slowing near a pedestrian)
    progress_reward_scale: float = 1.0  # multiplies r1 (per metre of progress, free driving)
    goal_bonus: float = 0.0  # added when the path is completed without collision
    step_penalty: float = 0.0  # subtracted at every step (a cost of time)
    # Seeds
    seed: int = 0
    num_seeds: int = 1  # agents trained at once (vmap)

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


def explore_probabilities(text: str) -> tuple[float, ...] | None:
    """The exploration distribution of ``explore_probs`` (normalised), None for uniform."""
    if text == "":
        return None
    p = [float(x) for x in text.split(",")]
    total = sum(p)
    return tuple(x / total for x in p)


def _probs_ok(text) -> bool:
    if not isinstance(text, str):
        return False
    if text == "":
        return True
    try:
        p = [float(x) for x in text.split(",")]
    except ValueError:
        return False
    return (len(p) == 4 and all(math.isfinite(x) and x >= 0 for x in p) and sum(p) > 0)


def validate(c: TrainConfig) -> None:
    """Raise one ValueError naming the first bad field and its value."""
    checks: list[tuple[str, bool, str]] = [
        ("scenario", c.scenario in SCENARIOS, f"one of {list(SCENARIOS)}"),
        ("network", c.network in NETWORKS, f"one of {list(NETWORKS)}"),
        ("optimizer", c.optimizer in ("rmsprop", "adam"), "'rmsprop' or 'adam'"),
        ("loss", c.loss in ("huber", "mse"), "'huber' or 'mse'"),
        ("obs_dtype", c.obs_dtype in ("float16", "float32"), "'float16' or 'float32'"),
        ("reward", c.reward in ("progress", "env"), "'progress' or 'env'"),
        ("guide_kind", c.guide_kind in ("creep", "lookahead"), "'creep' or 'lookahead'"),
        ("guide_model", c.guide_model in ("exact", "both"), "'exact' or 'both'"),
        ("obs_subcell", isinstance(c.obs_subcell, bool), "True or False"),
        ("obs_velocity", isinstance(c.obs_velocity, bool), "True or False"),
        ("shield", isinstance(c.shield, bool), "True or False"),
    ]
    for name in ("num_envs", "total_steps", "chunk_steps", "buffer_size", "batch_size",
                 "updates_per_iteration", "target_update_every", "num_seeds", "action_repeat",
                 "guide_commit"):
        checks.append((name, _positive_int(getattr(c, name)), "a positive integer"))
    for name in ("learning_starts", "eps_decay_steps", "checkpoint_every_chunks", "seed",
                 "imitation_decay_steps"):
        v = getattr(c, name)
        checks.append((name, isinstance(v, int) and not isinstance(v, bool) and v >= 0,
                       "a non-negative integer"))

    def finite(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    checks += [
        ("learning_rate", finite(c.learning_rate) and c.learning_rate > 0, "> 0"),
        ("learning_rate_end", finite(c.learning_rate_end) and c.learning_rate_end >= 0,
         ">= 0 (0: constant)"),
        ("rmsprop_decay", finite(c.rmsprop_decay) and 0 <= c.rmsprop_decay < 1, "in [0, 1)"),
        ("optimizer_eps", finite(c.optimizer_eps) and c.optimizer_eps > 0, "> 0"),
        ("max_grad_norm", finite(c.max_grad_norm) and c.max_grad_norm >= 0, ">= 0"),
        ("gamma", finite(c.gamma) and 0 <= c.gamma <= 1, "in [0, 1]"),
        ("per_alpha", finite(c.per_alpha) and c.per_alpha >= 0, ">= 0"),
        ("per_eps", finite(c.per_eps) and c.per_eps > 0, "> 0"),
        ("beta_start", finite(c.beta_start) and 0 <= c.beta_start <= 1, "in [0, 1]"),
        ("beta_end", finite(c.beta_end) and 0 <= c.beta_end <= 1, "in [0, 1]"),
        ("tau", finite(c.tau) and 0 < c.tau <= 1, "in (0, 1]"),
        ("eps_start", finite(c.eps_start) and 0 <= c.eps_start <= 1, "in [0, 1]"),
        ("eps_end", finite(c.eps_end) and 0 <= c.eps_end <= 1, "in [0, 1]"),
        ("guide_prob", finite(c.guide_prob) and 0 <= c.guide_prob <= 1, "in [0, 1]"),
        ("guide_gap_m", finite(c.guide_gap_m) and c.guide_gap_m >= 0, ">= 0"),
        ("guide_predict_s", finite(c.guide_predict_s) and c.guide_predict_s >= 0, ">= 0"),
        ("guide_margin_m", finite(c.guide_margin_m) and c.guide_margin_m >= 0, ">= 0"),
        ("guide_margin_s", finite(c.guide_margin_s) and c.guide_margin_s >= 0, ">= 0"),
        ("guide_corridor_m", not math.isnan(c.guide_corridor_m) and c.guide_corridor_m >= 0,
         ">= 0 (inf: everybody)"),
        ("guide_margin_above_mps",
         finite(c.guide_margin_above_mps) and c.guide_margin_above_mps >= 0, ">= 0"),
        ("guide_creep_mps", finite(c.guide_creep_mps) and c.guide_creep_mps >= 0, ">= 0"),
        ("shield_margin_m", finite(c.shield_margin_m) and c.shield_margin_m >= 0, ">= 0"),
        ("shield_margin_s", finite(c.shield_margin_s) and c.shield_margin_s >= 0, ">= 0"),
        ("shield_margin_above_mps",
         finite(c.shield_margin_above_mps) and c.shield_margin_above_mps >= 0, ">= 0"),
        ("shield_creep_mps", finite(c.shield_creep_mps) and c.shield_creep_mps >= 0, ">= 0"),
        ("act_q_tolerance", finite(c.act_q_tolerance) and c.act_q_tolerance >= 0, ">= 0"),
        ("imitation_weight", finite(c.imitation_weight) and c.imitation_weight >= 0, ">= 0"),
        ("imitation_margin", finite(c.imitation_margin) and c.imitation_margin >= 0, ">= 0"),
        ("imitation_brake_weight",
         finite(c.imitation_brake_weight) and c.imitation_brake_weight >= 0, ">= 0"),
        ("slowdown_reward_scale", finite(c.slowdown_reward_scale), "a finite number"),
        ("progress_reward_scale", finite(c.progress_reward_scale), "a finite number"),
        ("goal_bonus", finite(c.goal_bonus), "a finite number"),
        ("step_penalty", finite(c.step_penalty), "a finite number"),
        ("progress_per_m", finite(c.progress_per_m), "a finite number"),
        ("time_cost", finite(c.time_cost), "a finite number"),
        ("finish_bonus", finite(c.finish_bonus), "a finite number"),
        ("near_penalty_scale", finite(c.near_penalty_scale), "a finite number"),
        ("collision_scale", finite(c.collision_scale), "a finite number"),
    ]
    checks.append(("explore_probs", _probs_ok(c.explore_probs),
                   "'' or four non-negative numbers 'p0,p1,p2,p3' with a positive sum"))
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
        ("shield", not c.shield or (c.obs_subcell and c.obs_velocity),
         "False unless obs_subcell and obs_velocity are True (it reads the 7-layer grid)"),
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
                base: TrainConfig | None = None) -> TrainConfig:
    """A config from a JSON file (any subset of fields) and string overrides (``name -> text``)."""
    values: dict[str, Any] = {} if base is None else base.to_dict()
    known = {f.name: f for f in fields(TrainConfig)}
    if path is not None:
        data = json.loads(Path(path).read_text())
        if not isinstance(data, dict):
            raise ValueError(f"config: {path} must hold a JSON object (got {type(data).__name__})")
        for k, v in data.items():
            if k not in known:
                raise ValueError(f"{k}: unknown config field (in {path})")
            values[k] = v
    for k, text in (overrides or {}).items():
        if k not in known:
            raise ValueError(f"{k}: unknown config field")
        values[k] = parse_value(known[k], text)
    return TrainConfig(**values)
