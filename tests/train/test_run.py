"""Host runner: checkpoint resume equality, metrics file, learning curve, exported controller."""

import dataclasses
import json

import chex
import jax
import numpy as np
import pytest

from tests.train.toy_env import MatchEnv
from train.config import TrainConfig, load_config
from train.controller import load_controller
from train.run import run

CFG = dict(num_envs=4, total_steps=600, chunk_steps=200, network="light", buffer_size=256,
           learning_starts=64, batch_size=16, target_update_every=20, eps_decay_steps=300,
           optimizer="adam", learning_rate=1e-3, gamma=0.9, num_seeds=2, reward="env",
           action_repeat=1, guide_prob=0.0, checkpoint_every_chunks=1)
ENV = MatchEnv()


def test_killed_and_resumed_run_ends_like_an_uninterrupted_one(tmp_path):
    cfg = TrainConfig(**CFG)
    trained = {"full": [], "cut": []}  # the chunks each run trained, as its progress says
    full, rec_full = run(cfg, tmp_path / "full", env=ENV, make_figure=False,
                         progress=lambda r: trained["full"].append(r["chunk"]))
    # "Killed" after 2 of 3 chunks (the checkpoint of chunk 2 is on disk), then resumed.
    cut, _ = run(cfg, tmp_path / "cut", env=ENV, max_chunks=2, make_figure=False,
                 progress=lambda r: trained["cut"].append(r["chunk"]))
    assert trained == {"full": [0, 1, 2], "cut": [0, 1]}  # one call per chunk trained
    assert int(np.asarray(cut.iteration)[0]) == 2 * cfg.iterations_per_chunk
    assert not (tmp_path / "cut" / "controller.msgpack").exists()
    # The resumed run loads the checkpoint and trains only the chunk that is left: a resume
    # that restarted from chunk 0 would end with the same parameters (training is
    # deterministic), but would train (and report) chunks 0, 1 and 2 again.
    progress = []
    resumed, rec_res = run(cfg, tmp_path / "cut", env=ENV, resume=True,
                           progress=progress.append)
    assert [r["chunk"] for r in progress] == [2]
    assert progress[0]["env_steps"] == 3 * cfg.chunk_steps
    chex.assert_trees_all_equal(full.learner.params, resumed.learner.params)
    chex.assert_trees_all_equal(full.learner.target_params, resumed.learner.target_params)
    chex.assert_trees_all_equal(full.replay, resumed.replay)
    chex.assert_trees_all_equal(jax.random.key_data(full.key), jax.random.key_data(resumed.key))
    assert rec_res == rec_full
    # The two seeds (vmapped) are different agents.
    p = full.learner.params
    assert not jax.tree.all(jax.tree.map(lambda x: np.array_equal(x[0], x[1]), p))
    lines = (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["chunk"] for x in lines] == [0, 0, 1, 1, 2, 2]
    assert (tmp_path / "cut" / "learning_curve.png").stat().st_size > 1000
    saved = json.loads((tmp_path / "cut" / "config.json").read_text())
    assert saved == cfg.to_dict()
    # The exported controller is seed 0's online network and acts like it.
    ctrl = load_controller(tmp_path / "cut" / "controller.msgpack")
    p0 = jax.tree.map(lambda x: x[0], resumed.learner.params)
    chex.assert_trees_all_equal(ctrl.params, p0)
    obs, _ = jax.jit(jax.vmap(ENV.reset))(jax.random.split(jax.random.key(0), 8))
    q = jax.jit(ctrl.network.apply)(p0, obs)
    np.testing.assert_array_equal(np.asarray(jax.jit(ctrl.act)(obs)), np.argmax(np.asarray(q), -1))
    # Every checkpoint also left each seed's online network as a controller (snapshots).
    snaps = sorted(p.name for p in (tmp_path / "cut" / "snapshots").glob("*.msgpack"))
    its = [cfg.iterations_per_chunk * c for c in (1, 2, 3)]
    assert snaps == [f"iter{i:08d}_seed{s}.msgpack" for i in its for s in (0, 1)]
    last = load_controller(tmp_path / "cut" / "snapshots" / snaps[-1])
    chex.assert_trees_all_equal(last.params, jax.tree.map(lambda x: x[1], p))
    assert last.meta["env_steps"] == 3 * cfg.chunk_steps and last.meta["seed_index"] == 1
    # Resuming with another config is refused, naming the field.
    with pytest.raises(ValueError, match="gamma"):
        run(TrainConfig(**{**CFG, "gamma": 0.5}), tmp_path / "cut", env=ENV, resume=True)


def test_config_overrides_and_file(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"num_envs": 4, "chunk_steps": 400, "network": "light"}))
    cfg = load_config(f, {"gamma": "0.5", "prioritized": "false", "total_steps": "4_000"})
    assert (cfg.num_envs, cfg.chunk_steps, cfg.network) == (4, 400, "light")
    assert cfg.gamma == 0.5 and cfg.prioritized is False and cfg.total_steps == 4000
    with pytest.raises(ValueError, match="bogus"):
        load_config(None, {"bogus": "1"})
    with pytest.raises(ValueError, match="double"):
        load_config(None, {"double": "maybe"})


def test_the_recipe_files_load_and_the_shipped_one_is_the_default():
    """train/configs/shipped.json names every field and equals TrainConfig(); the paper's
    recipe has the published network and hyper-parameters; both round-trip through JSON."""
    from pathlib import Path

    folder = Path(__file__).resolve().parents[2] / "train" / "configs"
    shipped = load_config(folder / "shipped.json")
    assert shipped == TrainConfig()
    assert set(json.loads((folder / "shipped.json").read_text())) == set(TrainConfig().to_dict())
    paper = load_config(folder / "paper.json")
    assert (paper.network, paper.optimizer, paper.learning_rate, paper.gamma) == (
        "paper", "rmsprop", 2.5e-4, 0.95)
    assert (paper.buffer_size, paper.learning_starts, paper.batch_size,
            paper.target_update_every) == (10_000, 750, 32, 5000)
    assert (paper.per_alpha, paper.beta_start, paper.beta_end, paper.double,
            paper.prioritized) == (0.6, 0.4, 1.0, True, True)
    for cfg in (shipped, paper):
        assert TrainConfig(**json.loads(cfg.to_json())) == cfg


@pytest.mark.parametrize("text, field", [('{"gama": 0.9}', "gama"),
                                         ('{"gamma": 2.0}', "gamma"),
                                         ('{"num_envs": 0}', "num_envs"),
                                         ('{"guide_yield_kerb": 1}', "guide_yield_kerb"),
                                         ('[1, 2]', "config")])
def test_a_bad_recipe_file_is_one_error_naming_the_field(tmp_path, text, field):
    f = tmp_path / "bad.json"
    f.write_text(text)
    with pytest.raises(ValueError, match=field):
        load_config(f)


def test_the_stage3_recipe_starts_from_the_stage2_network():
    """train/configs/town_stage3.json loads and names the stage-2 controller, which exists and
    is the stage-2 recipe's network (the same `small` network and grid as stage 1's)."""
    from pathlib import Path

    from train.controller import load_controller

    root = Path(__file__).resolve().parents[2]
    stage3 = load_config(root / "train" / "configs" / "town_stage3.json")
    assert (stage3.reward, stage3.town_fraction, stage3.replay_obs) == ("safe", 0.75, "compact")
    assert stage3.init_controller == "train/data/stage2_controller.msgpack"
    stage2 = load_controller(root / stage3.init_controller)
    stage1 = load_controller(root / load_config(root / "train/configs/town.json").init_controller)
    assert stage2.meta["config"]["reward"] == "safe"
    assert stage2.meta["config"]["town_fraction"] == 0.5
    assert stage2.grid_config == stage1.grid_config


def test_the_shipped_controller_is_the_brake_margin_recipe():
    """train/configs/town_stage3_batch128.json is the stage-3 recipe with batch 128 and nothing
    else changed; train/configs/town_stage3_teacher.json is that with the cautious teacher in
    the town and the guide at the intersections at weight 3, and nothing else changed;
    train/configs/town_stage3_yield.json is that with a guide that yields at the kerb;
    train/configs/town_stage3_cautious_lookahead.json is that with the look-ahead driver's
    brakes in the town teacher; train/configs/town_stage3_guide_lookahead.json that with the
    look-ahead's brakes at the intersections too, its clearance from walkers on the
    carriageway only; train/configs/town_stage3_brake_margin.json that with a faster action
    than the teacher's losing by three margins; train/configs/town_stage3_one_teacher.json
    that with the intersections' teacher in the town too;
    train/configs/town_stage3_late_reply.json that with the look-ahead's plans holding each
    action two decisions. The shipped controller's description holds
    exactly the last config, the look-ahead snapshot's the cautious_lookahead recipe's, the
    yield snapshot's the yield recipe's, the teacher snapshot's the teacher
    recipe's, and the batch-128 snapshot's exactly the batch-128 recipe's."""
    from pathlib import Path

    from train.controller import load_controller

    root = Path(__file__).resolve().parents[2]
    configs = root / "train" / "configs"
    batch128 = load_config(configs / "town_stage3_batch128.json")
    stage3 = load_config(configs / "town_stage3.json")
    assert batch128 == dataclasses.replace(stage3, batch_size=128)
    recipe = load_config(configs / "town_stage3_teacher.json")
    assert recipe == dataclasses.replace(batch128, teacher_weight=3.0, teacher_in_town="cautious",
                                         teacher_at_intersections="guide")
    yielding = load_config(configs / "town_stage3_yield.json")
    assert yielding == dataclasses.replace(recipe, guide_yield_kerb=True)
    looking = load_config(configs / "town_stage3_cautious_lookahead.json")
    assert looking == dataclasses.replace(yielding, teacher_in_town="cautious_lookahead")
    both = load_config(configs / "town_stage3_guide_lookahead.json")
    assert both == dataclasses.replace(looking, teacher_at_intersections="guide_lookahead",
                                       lookahead_clear_on_road_only=True)
    braking = load_config(configs / "town_stage3_brake_margin.json")
    assert braking == dataclasses.replace(both, teacher_faster_margin_scale=3.0)
    one_teacher = load_config(configs / "town_stage3_one_teacher.json")
    assert one_teacher == dataclasses.replace(braking, teacher_in_town="guide_lookahead")
    late = load_config(configs / "town_stage3_late_reply.json")
    assert late == dataclasses.replace(one_teacher, lookahead_reaction_frames=6)
    data = root / "train" / "data"
    for path, config in (("controller.msgpack", braking),
                         ("lookahead_controller.msgpack", looking),
                         ("yield_controller.msgpack", yielding),
                         ("teacher_controller.msgpack", recipe),
                         ("batch128_controller.msgpack", batch128)):
        ctrl = load_controller(data / path)
        # Fields added since it was trained take their defaults (each off by default).
        assert TrainConfig(**ctrl.meta["config"]) == config, path
        assert set(ctrl.meta["config"]) <= set(config.to_dict())
        assert ctrl.network_name == config.network == "small"


def test_the_town_recipe_starts_from_the_stage1_network():
    """train/configs/town.json (stage 2) loads, names an existing stage-1 controller, trains
    in mixed worlds with the "safe" reward; start_from_controller puts that network in every
    seed, online and target, and refuses another network."""
    from pathlib import Path

    import jax
    import numpy as np

    from train.controller import load_controller
    from train.dqn import make_train
    from train.run import start_from_controller

    root = Path(__file__).resolve().parents[2]
    town = load_config(root / "train" / "configs" / "town.json")
    assert (town.reward, town.town_fraction, town.num_seeds) == ("safe", 0.5, 3)
    assert (root / town.init_controller).exists()
    cfg = TrainConfig(num_envs=2, chunk_steps=16, total_steps=16, buffer_size=32,
                      learning_starts=8, num_seeds=2, checkpoint_every_chunks=0,
                      init_controller=str(root / town.init_controller))
    tr = make_train(cfg)
    state = jax.jit(jax.vmap(tr.init))(jax.random.split(jax.random.key(0), 2))
    state = start_from_controller(state, cfg)
    want = load_controller(cfg.init_controller).params
    for got in (state.learner.params, state.learner.target_params):
        for seed in range(2):
            jax.tree.map(lambda a, b, s=seed: np.testing.assert_array_equal(a[s], b), got, want)
    with pytest.raises(ValueError, match="init_controller"):
        start_from_controller(state, TrainConfig(network="light",
                                                 init_controller=cfg.init_controller))


@pytest.mark.parametrize("recipe,network,rescale", [("town_critic.json", "small_safe", False),
                                                    ("town_rescaled.json", "small", True)])
def test_the_measured_stage3_variants_load_and_start_from_stage3(recipe, network, rescale):
    """The recipes of docs/experiments.md's stage-3 variants load and start from the stage-3
    network's copy, which exists."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    cfg = load_config(root / "train" / "configs" / recipe)
    assert (cfg.network, cfg.value_rescale, cfg.reward) == (network, rescale, "safe")
    assert cfg.init_controller == "train/data/stage3_controller.msgpack"
    assert (root / cfg.init_controller).exists()
