"""train.behaviour: collision counts of a driver in a recipe's training episodes."""

from pathlib import Path

import jax
import pytest

from tests.train.toy_env import MatchEnv
from train.behaviour import main, training_world_collisions
from train.config import TrainConfig
from train.networks import make_network

# The toy env: a wrong action ends the episode as a "collision", 8 right ones truncate it.
CFG = TrainConfig(num_envs=4, total_steps=600, chunk_steps=200, network="light", reward="env",
                  action_repeat=1, guide_prob=0.0)
ENV = MatchEnv()


def _network(seed):
    net = make_network("light", 4)
    obs, _ = ENV.reset(jax.random.key(0))
    return net, net.init(jax.random.key(seed), jax.tree.map(lambda x: x[None], obs))


def test_at_epsilon_one_the_network_plays_no_part_and_nearly_every_episode_collides():
    runs = [training_world_collisions(*_network(s), CFG, 1.0, n_envs=8, decisions=500,
                                      env=ENV) for s in (1, 2)]
    assert runs[0] == runs[1]  # two different networks, the same random driving
    r = runs[0]
    # a random action is wrong 3 times in 4; 8 right ones in a row (4^-8) truncate instead
    assert r["collisions"] == r["episodes"]
    assert abs(r["episodes"] - 0.75 * 8 * 500) < 4 * (8 * 500 * 0.75 * 0.25) ** 0.5
    assert r["collision_rate_low"] <= 100 * r["collision_rate"] <= r["collision_rate_high"]
    assert r["town_episodes"] == 0  # the toy has no town worlds


def test_same_seed_same_counts_and_greedy_differs_from_random():
    net, params = _network(3)
    a = training_world_collisions(net, params, CFG, 0.0, n_envs=8, decisions=200, env=ENV)
    b = training_world_collisions(net, params, CFG, 0.0, n_envs=8, decisions=200, env=ENV)
    assert a == b
    explored = training_world_collisions(net, params, CFG, 1.0, n_envs=8, decisions=200,
                                         env=ENV)
    assert a != explored  # at epsilon 0 the network's actions drive, not the random ones


@pytest.mark.parametrize("kwargs, field", [({"epsilon": 1.5}, "epsilon"),
                                           ({"epsilon": 0.1, "n_envs": 0}, "n_envs"),
                                           ({"epsilon": 0.1, "decisions": 2.5}, "decisions")])
def test_bad_settings_are_one_error_naming_the_field(kwargs, field):
    net, params = _network(0)
    with pytest.raises(ValueError, match=field):
        training_world_collisions(net, params, CFG, env=ENV, **kwargs)


def test_the_command_refuses_a_bad_epsilon_and_a_missing_controller(tmp_path, capsys):
    assert main([str(tmp_path / "none.msgpack")]) == 2
    assert "controller" in capsys.readouterr().err
    shipped = Path(__file__).resolve().parents[2] / "train" / "data" / "controller.msgpack"
    assert main([str(shipped), "--epsilon", "0.05", "2"]) == 2
    assert "--epsilon" in capsys.readouterr().err
