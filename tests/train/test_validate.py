"""python -m train.validate: a controller's town runs and 3-way episodes on a seed of its own."""

from __future__ import annotations

import json

import pytest

from train import validate as val
from train.controller import DEFAULT_CONTROLLER
from train.evaluate import EVAL_SEED


@pytest.mark.parametrize("seed", [0, EVAL_SEED, -1, True, 1.5, "7"])
def test_the_experiment_seed_the_test_seed_and_non_seeds_are_one_error_naming_seed(seed):
    with pytest.raises(ValueError, match="--seed") as err:
        val.check_seed(seed)
    assert repr(seed) in str(err.value) or str(seed) in str(err.value)


@pytest.mark.parametrize("field, kwargs", [("--town-runs", {"town_runs": 0}),
                                           ("--episodes", {"episodes": -3}),
                                           ("--town-runs", {"town_runs": 2.0})])
def test_bad_sizes_are_refused_before_any_work(field, kwargs):
    with pytest.raises(ValueError, match=field):
        val.validate(["no/such/controller.msgpack"], **kwargs)


@pytest.fixture
def keep_xla_flags(monkeypatch):
    """main() asks for one host device per core through XLA_FLAGS: undone after the test."""
    import os

    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))


def test_a_missing_controller_is_one_error_naming_it(tmp_path, capsys, keep_xla_flags):
    missing = tmp_path / "gone.msgpack"
    assert val.main([str(missing), "--town-runs", "1"]) == 2
    err = capsys.readouterr().err
    assert "controller" in err and str(missing) in err


def test_the_shipped_controller_on_one_run_per_traversal(tmp_path, capsys, keep_xla_flags):
    """147 town runs and 16 3-way episodes: the figures add up, the intervals hold the
    shares, and the JSON written is what was printed."""
    out = tmp_path / "val.json"
    assert val.main([str(DEFAULT_CONTROLLER), "--seed", "20261225", "--town-runs", "1",
                     "--episodes", "16", "--out", str(out)]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    rows = json.loads(out.read_text())
    assert len(rows) == len(printed) == 1
    row = rows[0]
    assert row["seed"] == 20261225 and row["town_runs"] == 147
    assert 0 <= row["town_collision_runs"] <= row["town_collisions"]
    free = 1 - row["town_collision_runs"] / 147
    assert row["town_collision_free"] == pytest.approx(free)
    assert row["town_collision_free_low"] <= 100 * free <= row["town_collision_free_high"]
    assert 0 <= row["town_timeouts"] <= 147 and row["town_mean_duration_s"] > 0
    three = row["three_way"]
    assert three["episodes"] == 16
    for rate in ("collision_free", "success"):
        assert three[f"{rate}_low"] <= three[rate] <= three[f"{rate}_high"]
    assert printed[0] == val.line(row)
    assert f"town {row['town_collision_runs']} of 147 runs" in printed[0]
