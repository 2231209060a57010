"""A trained Q-network packaged as a driver: small msgpack weights plus a JSON description.

``controller.msgpack`` holds the online parameters (``flax.serialization``, no orbax needed to
load); ``controller.json`` names the network and keeps the training config and the command that
produced it, and may name an action rule (``"q_tolerance"``) and a shield (``"shield"``,
:mod:`train.shield`). :func:`load_controller` with no argument loads the one shipped in
``train/data``: weights trained by Double DQN with imitation of a look-ahead teacher, acting by
the fastest action within ``q_tolerance`` = 0.8 of the best Q-value, behind an exact-model
shield.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from flax import serialization

from crowdsim.atomic import atomic_path, write_text
from train.networks import make_network

DATA_DIR = Path(__file__).parent / "data"
DEFAULT_CONTROLLER = DATA_DIR / "controller.msgpack"


@dataclass(frozen=True)
class Controller:
    """A Q-network driver, optionally behind a shield.

    ``act(obs)``: i32[...] actions for observations with any batch shape [...], the network's
    proposal alone: the fastest action whose Q-value is within ``q_tolerance`` of the best
    (:func:`fastest_within`; the greedy argmax when ``q_tolerance`` is 0). ``policy(env)``: the
    driver as it is meant to drive, each proposal put through its ``shield`` when it has one.
    ``action_repeat``: each action is meant to be held for that many simulator frames (the
    decision interval it was trained with; 1 for controllers that record none).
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
    def obs_config(self):
        """The :class:`crowdsim.observation.ObsConfig` of the grid it was trained on: the
        paper's 3 layers, with the sub-cell offsets and/or velocities its training config's
        ``obs_subcell`` / ``obs_velocity`` name (controllers that record neither: 5 layers
        mean the offsets), checked against its ``grid_shape``."""
        from crowdsim.observation import N_LAYERS, ObsConfig

        shape = self.meta.get("grid_shape", (N_LAYERS,))
        layers = int(shape[0])
        cfg = self.meta.get("config", {})
        config = ObsConfig(subcell=bool(cfg.get("obs_subcell", layers == N_LAYERS + 2)),
                           velocity=bool(cfg.get("obs_velocity", False)))
        if config.n_layers != layers:
            raise ValueError(f"controller: grid_shape {shape!r} has {layers} layers; its config "
                             f"(obs_subcell={config.subcell}, obs_velocity={config.velocity}) "
                             f"makes {config.n_layers}")
        return config

    @property
    def shield(self):
        """The :class:`train.shield.Shield` its description names (``"shield"``), or None."""
        if "shield" not in self.meta:
            return None
        from train.shield import Shield

        return Shield.from_meta(dict(self.meta["shield"]), self.action_repeat)

    @property
    def grid_config(self):
        """The grid it reads: ``obs_config``'s, or the shield's 7 layers when it has one (the
        network then reads their first ``obs_config.n_layers``)."""
        if self.shield is None:
            return self.obs_config
        from train.shield import SHIELD_GRID

        net = self.obs_config
        if net.velocity and not net.subcell:
            raise ValueError("controller: a shield's 7-layer grid starts with the offsets; a "
                             "network trained on velocities without offsets cannot read it")
        return SHIELD_GRID

    def q_values(self, obs) -> jax.Array:
        """f32[..., 4]: Q-values (obs: ``grid f32[..., L, 40, 30]`` with L >= ``obs_config``'s
        layers, of which the network reads the first ones; ``speed f32[...]`` m/s)."""
        n = self.obs_config.n_layers
        if obs.grid.shape[-3] != n:
            obs = obs.replace(grid=obs.grid[..., :n, :, :])
        return self.network.apply(self.params, obs)

    @property
    def q_tolerance(self) -> float:
        """Q-value slack of its action rule (``"q_tolerance"`` in its description; 0: greedy):
        it takes the fastest action whose Q-value is within this of the best one."""
        return check_q_tolerance(self.meta.get("q_tolerance", 0.0))

    def act(self, obs) -> jax.Array:
        """i32[...]: the network's action (0: full brake ... 3: full throttle), without the
        shield: the fastest one whose Q-value is within ``q_tolerance`` of the best
        (:func:`fastest_within`; with ``q_tolerance`` 0 the argmax). Jittable, vmappable."""
        return fastest_within(self.q_values(obs), self.q_tolerance)

    def policy(self, env=None):
        """As a ``crowdsim.evaluate`` policy ``(key, obs, state, params) -> i32[]`` (one decision
        per call: with ``action_repeat > 1`` the caller holds it for that many frames, as
        :func:`train.evaluate.evaluate_all` does). With a shield, `env` (the intersection env
        whose ``_transition`` plays its roll-outs) is needed and the observations must be
        ``grid_config``'s."""
        shield = self.shield
        if shield is not None and env is None:
            raise ValueError("controller: its shield needs the env (policy(env))")

        def policy(key, obs, state, env_params):
            del key
            proposed = self.act(obs)
            if shield is None:
                return proposed
            from train.shield import shielded_action

            car = getattr(state, "inner", state).car
            return shielded_action(shield, env, obs, car, env_params, proposed)[0]

        return policy


def check_q_tolerance(value) -> float:
    """`value` as a float, or ValueError naming ``q_tolerance`` unless it is finite and >= 0."""
    try:
        tol = float(value)
    except (TypeError, ValueError):
        tol = math.nan
    if not (math.isfinite(tol) and tol >= 0.0):
        raise ValueError(f"controller: q_tolerance must be a finite number >= 0 (got {value!r})")
    return tol


def fastest_within(q, tolerance: float) -> jax.Array:
    """i32[...]: for Q-values f32[..., A] (actions ordered from full brake to full throttle),
    the highest action index whose Q-value is at least ``max(q) - tolerance``; tolerance 0 is
    the plain argmax (the first of equal maxima)."""
    if tolerance == 0.0:
        return jnp.argmax(q, axis=-1).astype(jnp.int32)
    near_best = q >= jnp.max(q, axis=-1, keepdims=True) - tolerance
    index = jnp.arange(q.shape[-1], dtype=jnp.int32)
    return jnp.max(jnp.where(near_best, index, -1), axis=-1).astype(jnp.int32)


def copy_controller(src: str | Path, dst: str | Path, **meta_updates) -> None:
    """Copy the controller at `src` (``.msgpack`` + ``.json``) to `dst` with `meta_updates`
    merged into its description (the weights are unchanged). Each file is written atomically."""
    import shutil

    src, dst = Path(src), Path(dst)
    if not src.exists():
        raise FileNotFoundError(f"controller: no weights at {src}")
    meta = json.loads(src.with_suffix(".json").read_text())
    meta.update(meta_updates)
    dst.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)
    write_text(dst.with_suffix(".json"), json.dumps(meta, indent=2, sort_keys=True) + "\n")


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
