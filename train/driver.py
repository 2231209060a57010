"""The trained controller as a ``crowdsim`` driver of the town traversals.

A ``crowdsim`` driver is a plain ``DriverInput -> i32[]`` action function that the Monte Carlo
engine calls once per decision and per run (it vmaps it over runs); the DQN driver decides every
``frames_per_decision`` frames (the controller's ``decision_frames``: 1 unless its JSON or
``make_dqn_driver(decision_frames=...)`` says otherwise) and holds each action in between. It
sees the town exactly as the controller saw its intersections: the ego-centric 40 x 30 grid of
:mod:`crowdsim.observation` (occupancy, relative speed, relative heading of the pedestrians,
plus the layers its ``grid_config`` names: sub-cell offsets and/or walking velocities) and the
ego speed, and picks one of the same four throttle actions greedily (``Controller.act_among``:
for the ``small`` network without building the grid, its patch layer summed from the
pedestrians);
steering still follows the path's waypoints (pure pursuit). It knows nothing of the town's
turns or speed advice.

``make_dqn_driver(checkpoint=None)``: the shipped controller by default, or a
``controller.msgpack`` file (or a folder holding one) written by ``python -m train``. It lives in
``train`` (above ``crowdsim``, below ``eval``) so that the experiment and every command line that
drives with the controller import it without climbing up: ``crowdsim`` imports nothing of the
project's other packages.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np

from crowdsim.driver import DriverInput
from crowdsim.observation import ObsConfig, footprint_mask, observe
from crowdsim.rollout import SimConfig


@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True, eq=False)
class DqnDriver:
    """A trained controller's greedy action on the town's ego-centric grid
    (``Controller.act``).

    A JAX pytree whose leaves are the network's weights: the engine compiles once per network
    (its name, what acting reads of its description, the grid and the footprint) and takes the
    weights as arguments, so every controller of one architecture drives in one compiled
    program (``crowdsim.rollout.driver_parts``).
    """

    controller: object  # train.controller.Controller
    obs_config: ObsConfig
    footprint: np.ndarray  # bool[rows, cols], the ego's cells of layer 0

    def tree_flatten(self):
        """(weights, static): the static part is hashable and equal for every controller of
        one network that acts alike."""
        static = (self.controller.network_name,
                  json.dumps(self.controller.acting_meta(), sort_keys=True),
                  self.obs_config, self.footprint.shape, self.footprint.tobytes())
        return (self.controller.params,), static

    @classmethod
    def tree_unflatten(cls, static, children):
        from train.controller import Controller

        name, meta, obs_config, shape, footprint = static
        controller = Controller(network_name=name, params=children[0], meta=json.loads(meta))
        return cls(controller=controller, obs_config=obs_config,
                   footprint=np.frombuffer(footprint, bool).reshape(shape))

    @property
    def frames_per_decision(self) -> int:
        """Frames each action is held: the controller's ``decision_frames``."""
        return int(getattr(self.controller, "decision_frames", 1))

    def __call__(self, view: DriverInput) -> jax.Array:
        if self.obs_config == self.controller.grid_config:
            return self.controller.act_among(view.car, view.peds, self.footprint, view.route)
        return self.controller.act(observe(view.car, view.peds, self.obs_config, self.footprint,
                                           view.route))


def resolve_checkpoint(checkpoint: str | Path | None,
                       option: str = "--checkpoint") -> Path | None:
    """The controller weights file for `option` (a file, or a folder holding
    ``controller.msgpack``); None for the shipped controller. Raises ValueError naming
    `option` and the path."""
    if checkpoint is None:
        return None
    path = Path(checkpoint)
    if path.is_dir():
        path = path / "controller.msgpack"
    if not path.is_file():
        raise ValueError(f"{option}: no controller weights at {str(path)!r}")
    if not path.with_suffix(".json").is_file():
        raise ValueError(
            f"{option}: {str(path)!r} has no description {path.stem}.json beside it"
        )
    return path


def make_dqn_driver(checkpoint=None, config: SimConfig | None = None,
                    obs_config: ObsConfig | None = None,
                    decision_frames: int | None = None) -> DqnDriver:
    """The DQN driver of the controller at `checkpoint` (default: the shipped one), on the
    grid it was trained on unless `obs_config` says otherwise, deciding every
    `decision_frames` frames (default: the controller's own, 1 unless its JSON sets it)."""
    from train.controller import load_controller

    config = config or SimConfig()
    controller = load_controller(resolve_checkpoint(checkpoint))
    if decision_frames is not None:
        controller = controller.deciding_every(decision_frames)
    obs_config = obs_config or controller.grid_config
    footprint = footprint_mask(obs_config, config.vehicle.length_m, config.vehicle.width_m)
    return DqnDriver(controller=controller, obs_config=obs_config, footprint=footprint)
