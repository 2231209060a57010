"""A trained Q-network packaged as a driver: small msgpack weights plus a JSON description.

``controller.msgpack`` holds the online parameters (``flax.serialization``, no orbax needed to
load); ``controller.json`` names the network and keeps the training config and the command that
produced it. A controller acts greedily on its Q-values: the network is the whole driver.
:func:`load_controller` with no argument loads the one shipped in ``train/data``, trained by
``python -m train --config train/configs/shipped.json``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from flax import serialization, struct

from crowdsim.atomic import atomic_path, write_text
from train.networks import make_network

DATA_DIR = Path(__file__).parent / "data"
DEFAULT_CONTROLLER = DATA_DIR / "controller.msgpack"


@dataclass(frozen=True)
class Controller:
    """A Q-network driver.

    ``act(obs)``: i32[...] greedy actions for observations with any batch shape [...].
    ``action_repeat``: the decision interval it was trained with, in simulator frames (each
    training transition held its action that long; 1 for controllers that record none).
    ``decision_frames``: the interval it drives at, in the engine and in every evaluation:
    its JSON's ``decision_frames`` when set, else 1, a decision at every frame as in the
    paper (:meth:`deciding_every` changes it).
    ``critic_threshold``: for a network with a safety critic (:mod:`train.safety`), the
    greedy rule's threshold on its collision probability.
    """

    network_name: str
    params: Any
    meta: dict

    @property
    def network(self):
        return make_network(self.network_name, int(self.meta.get("n_actions", 4)))

    @property
    def action_repeat(self) -> int:
        """Frames (of the 15 FPS simulator) each decision is held for; 1 when not recorded."""
        return int(self.meta.get("action_repeat", 1))

    @property
    def decision_frames(self) -> int:
        """Frames (of the 15 FPS simulator) each decision is held for when it drives: the
        JSON's ``decision_frames``, else 1 (it decides at every frame)."""
        return int(self.meta.get("decision_frames", 1))

    def deciding_every(self, frames: int) -> Controller:
        """The same network driving with one decision every `frames` frames (a positive
        integer; the engine also asks that it divide the fps). Raises ValueError naming it."""
        if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
            raise ValueError(f"decision_frames: must be a positive integer (got {frames!r})")
        return replace(self, meta={**self.meta, "decision_frames": frames})

    def acting_meta(self) -> dict:
        """What acting reads of the description (JSON-able): the controller
        ``Controller(network_name, params, acting_meta())`` acts exactly as this one does, and
        two controllers of one network with equal acting metas differ only in their weights."""
        config = self.meta.get("config", {})
        meta = {"n_actions": self.n_actions, "decision_frames": self.decision_frames,
                "config": {k: bool(config.get(k, False))
                           for k in ("obs_subcell", "obs_velocity", "obs_path")}}
        if getattr(self.network, "critic", False):  # the threshold is read only with a critic
            meta["critic_threshold"] = self.critic_threshold
        if "grid_shape" in self.meta:
            meta["grid_shape"] = list(self.meta["grid_shape"])
        return meta

    @property
    def grid_config(self):
        """The :class:`crowdsim.observation.ObsConfig` of the grid it was trained on: the
        paper's 3 layers, with the sub-cell offsets, velocities and path layer its training
        config's ``obs_subcell`` / ``obs_velocity`` / ``obs_path`` name, checked against its
        ``grid_shape``."""
        from crowdsim.observation import N_LAYERS, ObsConfig

        shape = self.meta.get("grid_shape", (N_LAYERS,))
        layers = int(shape[0])
        cfg = self.meta.get("config", {})
        config = ObsConfig(subcell=bool(cfg.get("obs_subcell", False)),
                           velocity=bool(cfg.get("obs_velocity", False)),
                           path=bool(cfg.get("obs_path", False)))
        if config.n_layers != layers:
            raise ValueError(f"controller: grid_shape {shape!r} has {layers} layers; its config "
                             f"(obs_subcell={config.subcell}, obs_velocity={config.velocity}, "
                             f"obs_path={config.path}) makes {config.n_layers}")
        return config

    @property
    def critic_threshold(self) -> float:
        """The greedy rule's threshold on the critic's collision probability: the JSON's own
        ``critic_threshold`` when set (chosen after training), else its training config's
        (1.0, the plain argmax, when neither has one)."""
        if "critic_threshold" in self.meta:
            return float(self.meta["critic_threshold"])
        return float(self.meta.get("config", {}).get("critic_threshold", 1.0))

    def outputs(self, obs) -> jax.Array:
        """f32[..., 4] Q-values, or f32[..., 8] Q-values then critic logits for a network with
        a safety critic (obs: ``grid f32[..., L, 40, 30]`` on ``grid_config``, ``speed
        f32[...]`` m/s)."""
        return self.network.apply(self.params, obs)

    def q_values(self, obs) -> jax.Array:
        """f32[..., 4]: the task head's Q-values."""
        return self.outputs(obs)[..., : self.n_actions]

    @property
    def n_actions(self) -> int:
        return int(self.meta.get("n_actions", 4))

    def decide(self, outputs) -> jax.Array:
        """i32[...]: the greedy action of the network's `outputs` (the argmax of the Q-values;
        with a critic, the best among the actions it rates at most ``critic_threshold``)."""
        from train.safety import decide

        return decide(outputs, self.n_actions, self.critic_threshold)

    def act(self, obs) -> jax.Array:
        """i32[...]: the greedy action (0: full brake ... 3: full throttle). Jittable,
        vmappable."""
        return self.decide(self.outputs(obs))

    def act_among(self, car, peds, footprint, route=None) -> jax.Array:
        """i32[]: the greedy action of one ego `car` among `peds` (a crowdsim ``Vehicle`` and
        ``Pedestrians``) on its grid, `footprint` bool[rows, cols] the ego's cells, `route` the
        car's ``Route`` (for a grid with the path layer). Equal to ``act(observe(car, peds,
        grid_config, footprint, route))`` up to float summation order; the ``small`` network
        computes it from the pedestrians in view without building the grid
        (:func:`train.networks.small_q_from_pages`)."""
        from crowdsim.observation import background, observe, observe_pages
        from train.networks import SmallQNetwork, small_q_from_pages

        config = self.grid_config
        network = self.network
        if not isinstance(network, SmallQNetwork):
            return self.act(observe(car, peds, config, footprint, route))
        n_pages, page, path_cell = observe_pages(car, peds, config, route)
        out = small_q_from_pages(network, self.params, n_pages, page, car.speed,
                                 background(config, footprint), config.n_rows, config.n_cols,
                                 path_cell)
        return self.decide(out)

    def policy(self) -> GreedyPolicy:
        """As a ``crowdsim.evaluate`` policy ``(key, obs, state, params) -> i32[]`` (one decision
        per call: with ``decision_frames > 1`` the caller holds it for that many frames, as
        :func:`train.evaluate.evaluate_all` does). It is a pytree whose leaves are the network
        parameters, so the evaluation of every controller of one architecture is one
        compilation."""
        return GreedyPolicy(network_name=self.network_name, n_actions=self.n_actions,
                            critic_threshold=self.critic_threshold, params=self.params)


@struct.dataclass
class GreedyPolicy:
    """A controller's greedy action as a ``crowdsim.evaluate`` policy; the network parameters
    are pytree leaves (arguments of a compiled evaluation, not constants in it)."""

    network_name: str = struct.field(pytree_node=False)
    n_actions: int = struct.field(pytree_node=False)
    critic_threshold: float = struct.field(pytree_node=False, default=1.0)
    params: Any = None

    def __call__(self, key, obs, state, env_params) -> jax.Array:
        """i32[]: the controller's greedy action for `obs` (the other arguments are not
        read)."""
        del key, state, env_params
        meta = {"n_actions": self.n_actions, "critic_threshold": self.critic_threshold}
        return Controller(self.network_name, self.params, meta).act(obs)


def copy_controller(src: str | Path, dst: str | Path) -> None:
    """Copy the controller at `src` (``.msgpack`` + ``.json``) to `dst`, each file atomically."""
    import shutil

    src, dst = Path(src), Path(dst)
    if not src.exists():
        raise FileNotFoundError(f"controller: no weights at {src}")
    dst.parent.mkdir(parents=True, exist_ok=True)
    for s, d in ((src, dst), (src.with_suffix(".json"), dst.with_suffix(".json"))):
        with atomic_path(d) as tmp:
            shutil.copyfile(s, tmp)


def save_controller(path: str | Path, network_name: str, params, meta: dict) -> None:
    """Write ``path`` (msgpack weights) and its ``.json`` description, each atomically."""
    path = Path(path)
    params = jax.device_get(params)
    with atomic_path(path) as tmp:
        tmp.write_bytes(serialization.to_bytes(params))
    write_text(path.with_suffix(".json"),
               json.dumps({"network": network_name, **meta}, indent=2, sort_keys=True) + "\n")


def load_controller(path: str | Path | None = None) -> Controller:
    """The controller at `path` (default: the shipped ``train/data/controller.msgpack``)."""
    path = Path(DEFAULT_CONTROLLER if path is None else path)
    if not path.exists():
        raise FileNotFoundError(f"controller: no weights at {path}")
    meta = json.loads(path.with_suffix(".json").read_text())
    name = meta.pop("network")
    network = make_network(name, int(meta.get("n_actions", 4)))
    from crowdsim.observation import Observation

    shape = tuple(meta.get("grid_shape", (3, 40, 30)))
    dummy = Observation(grid=jnp.zeros(shape, jnp.float32), speed=jnp.zeros((), jnp.float32))
    # Only the tree's structure is needed: shapes, no initialisation to compute or compile.
    template = jax.eval_shape(network.init, jax.random.key(0), dummy)
    params = serialization.from_bytes(template, path.read_bytes())
    params = jax.tree.map(jnp.asarray, params)
    return Controller(network_name=name, params=params, meta=meta)
