"""train: Double DQN with proportional prioritized replay, jitted end to end on crowdsim's env.

The shipped controller (``train/data/controller.msgpack``) as a driver::

    from train import load_controller
    ctrl = load_controller()            # or load_controller("path/to/controller.msgpack")
    actions = ctrl.act(obs)             # obs: crowdsim.Observation with batch [B] -> i32[B]

Training: :func:`train.dqn.make_train` (``python -m train``); evaluation: :mod:`train.evaluate`.
"""

from train.config import TrainConfig, load_config
from train.controller import Controller, load_controller, save_controller
from train.dqn import make_train
from train.replay import PrioritizedReplay

__all__ = ["Controller", "PrioritizedReplay", "TrainConfig", "load_config", "load_controller",
           "make_train", "save_controller"]
