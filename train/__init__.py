"""train: Double DQN with proportional prioritized replay, jitted end to end on crowdsim's env.

The shipped controller (``train/data/controller.msgpack``) as a driver::

    from train import load_controller
    ctrl = load_controller()            # or load_controller("path/to/controller.msgpack")
    action = ctrl.act(obs)              # i32[...]: the network's proposal for obs (batch [...])

``obs`` is a :class:`crowdsim.Observation` on ``ctrl.grid_config`` (the shipped one reads the
7-layer grid: ``env, params = crowdsim.make("intersection-3way")``, ``params =
params.replace(obs=ctrl.grid_config)``, ``obs, state = env.reset(key, params)``). ``act`` is
the network alone (the fastest action within ``ctrl.q_tolerance`` of the best Q-value); the
shipped controller drives behind its shield: ``ctrl.policy(env)(key, obs, state, params)``
gives the shielded action i32[] of one env state. Hold each action for ``ctrl.action_repeat``
frames.

Training: :func:`train.dqn.make_train` (``python -m train``); evaluation: :mod:`train.evaluate`.
"""

from train.config import TrainConfig, load_config
from train.controller import Controller, load_controller, save_controller
from train.dqn import make_train
from train.replay import PrioritizedReplay

__all__ = ["Controller", "PrioritizedReplay", "TrainConfig", "load_config", "load_controller",
           "make_train", "save_controller"]
