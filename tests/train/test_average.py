"""Weight averaging (TrainConfig.average_decay): the moving average against a NumPy
recurrence, the online training untouched by it, the exported and snapshot networks, resume."""

import jax
import numpy as np
import pytest

from tests.train.toy_env import MatchEnv
from train.config import TrainConfig
from train.controller import load_controller
from train.dqn import make_train
from train.run import run

CFG = dict(num_envs=4, total_steps=600, chunk_steps=200, network="light", buffer_size=256,
           learning_starts=64, batch_size=16, target_update_every=20, eps_decay_steps=300,
           optimizer="adam", learning_rate=1e-3, gamma=0.9, num_seeds=2, reward="env",
           action_repeat=1, guide_prob=0.0, checkpoint_every_chunks=1)
ENV = MatchEnv()
DECAY = 0.75


def _numpy(tree):
    return jax.tree.map(lambda x: np.asarray(x, np.float64), jax.device_get(tree))


def test_the_average_follows_its_recurrence_update_by_update():
    """After each update, average = old average + (1 - decay) (new online - old average),
    computed here in NumPy (float64) from the online networks the updates hand back; it starts
    at the initial weights and lags the online network."""
    tr = make_train(TrainConfig(**{**CFG, "average_decay": DECAY}), ENV)
    state = jax.jit(tr.run_chunk)(jax.jit(tr.init)(jax.random.key(0)))[0]
    upd = jax.jit(tr.update)
    learner, replay = state.learner, state.replay
    expected = _numpy(learner.average_params)
    for i in range(4):
        learner, replay, _ = upd(learner, replay, jax.random.key(30 + i), 0.5)
        online = _numpy(learner.params)
        expected = jax.tree.map(lambda a, p: a + (1 - DECAY) * (p - a), expected, online)
        got = _numpy(learner.average_params)
        jax.tree.map(lambda g, e: np.testing.assert_allclose(g, e, rtol=1e-5, atol=1e-6),
                     got, expected)
    lag = jax.tree.map(lambda a, p: float(np.max(np.abs(a - p))), got, online)
    assert max(jax.tree.leaves(lag)) > 0  # not a copy of the online network


def test_without_averaging_the_average_is_the_online_network():
    tr = make_train(TrainConfig(**CFG), ENV)
    state = jax.jit(tr.run_chunk)(jax.jit(tr.init)(jax.random.key(0)))[0]
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(state.learner.average_params),
                 jax.device_get(state.learner.params))


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """The same run with and without averaging, and the averaged one killed and resumed."""
    root = tmp_path_factory.mktemp("average")
    plain, _ = run(TrainConfig(**CFG), root / "plain", env=ENV, make_figure=False)
    cfg = TrainConfig(**{**CFG, "average_decay": DECAY})
    averaged, records = run(cfg, root / "averaged", env=ENV, make_figure=False)
    run(cfg, root / "cut", env=ENV, max_chunks=2, make_figure=False)
    resumed, resumed_records = run(cfg, root / "cut", env=ENV, resume=True, make_figure=False)
    return root, plain, averaged, records, resumed, resumed_records


def test_averaging_leaves_the_online_training_bit_for_bit(two_runs):
    """The average is only read out: the online networks, replay and keys are those of the
    same run without it."""
    _, plain, averaged, _, _, _ = two_runs
    for field in ("params", "target_params"):
        jax.tree.map(np.testing.assert_array_equal, jax.device_get(getattr(plain.learner, field)),
                     jax.device_get(getattr(averaged.learner, field)))
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(plain.replay.nodes),
                 jax.device_get(averaged.replay.nodes))


def test_snapshots_and_controller_are_the_average_and_online_ones_are_kept(two_runs):
    root, plain, averaged, _, _, _ = two_runs
    run_dir = root / "averaged"
    ctrl = load_controller(run_dir / "controller.msgpack")
    assert ctrl.meta["weights"] == "average"
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(ctrl.params),
                 jax.device_get(jax.tree.map(lambda x: x[0], averaged.learner.average_params)))
    last = sorted((run_dir / "snapshots").glob("*.msgpack"))[-1]
    assert last.name.endswith("_seed1.msgpack")
    snap = load_controller(last)
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(snap.params),
                 jax.device_get(jax.tree.map(lambda x: x[1], averaged.learner.average_params)))
    online = load_controller(run_dir / "online" / "snapshots" / last.name)
    assert online.meta["weights"] == "online"
    # The online snapshot is the plain run's own snapshot, byte for byte.
    plain_snap = root / "plain" / "snapshots" / last.name
    assert (run_dir / "online" / "snapshots" / last.name).read_bytes() == plain_snap.read_bytes()
    assert load_controller(plain_snap).meta["weights"] == "online"
    assert not (root / "plain" / "online").exists()


def test_a_killed_and_resumed_averaged_run_ends_with_the_same_average(two_runs):
    _, _, averaged, records, resumed, resumed_records = two_runs
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(averaged.learner.average_params),
                 jax.device_get(resumed.learner.average_params))
    assert resumed_records == records


@pytest.mark.parametrize("value", [-0.1, 1.0, float("nan")])
def test_a_bad_decay_is_one_error_naming_the_field(value):
    with pytest.raises(ValueError, match="average_decay"):
        TrainConfig(**{**CFG, "average_decay": value})
