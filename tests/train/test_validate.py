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


def _row(name, town_hit, three_cf, success, town_runs=1470, episodes=1000):
    """A validate() row with the fields the choice reads."""
    return {"controller": name, "town_runs": town_runs, "town_collision_runs": town_hit,
            "town_collision_free": (town_runs - town_hit) / town_runs,
            "three_way": {"episodes": episodes, "collision_free": three_cf, "success": success}}


# The confirmation of docs/experiments.md on seed 20261223 (3-way CF and success as printed)
FAST = _row("seed 1 at 40,000", 24, 0.975, 0.864)
SAFE = _row("seed 2 at 200,000", 8, 0.981, 0.746)
OLD = _row("batch-128", 23, 0.992, 0.699)


def test_the_score_and_the_collided_count_by_hand():
    # 0.746 - 3 x 0.019 - 3 x 8 / 1470 = 0.746 - 0.057 - 0.016327
    assert val.score(SAFE) == pytest.approx(0.672673, abs=1e-6)
    assert val.collided(SAFE) == 8 + 19 and val.collided(FAST) == 24 + 25
    assert val.collided(OLD) == 23 + 8


def test_a_higher_score_bought_with_collisions_is_not_the_choice():
    assert val.score(FAST) > val.score(SAFE) > val.score(OLD)
    assert val.choose([FAST, SAFE], OLD) is SAFE
    assert val.choose([FAST, SAFE]) is FAST  # without an incumbent: the best score
    assert val.choose([FAST], OLD) is None  # collides more than the incumbent
    assert val.choose([_row("as many", 23, 0.992, 0.9)], OLD) is None  # not fewer
    tie = _row("same", 8, 0.981, 0.746)
    assert val.choose([SAFE, tie], OLD) is SAFE


def test_the_command_line_chooses_against_the_incumbent(tmp_path, capsys, monkeypatch,
                                                          keep_xla_flags):
    """--incumbent: its row is validated last, the choice printed and written (the figures
    come from a stand-in for validate(); the rule is what is tested)."""
    rows = {"a.msgpack": FAST, "b.msgpack": SAFE, "inc.msgpack": OLD}
    seen = {}

    def fake_validate(paths, seed, town_runs, episodes):
        seen["paths"] = list(paths)
        return [{**rows[p], "controller": p, "seed": seed, "town_collisions": 0,
                 "town_timeouts": 0, "town_mean_duration_s": 170.0,
                 "town_collision_free_low": 0.0, "town_collision_free_high": 100.0,
                 "three_way": {**rows[p]["three_way"], "collision_free_low": 0.0,
                               "collision_free_high": 1.0, "success_low": 0.0,
                               "success_high": 1.0, "timeout": 0.0}} for p in paths]

    monkeypatch.setattr(val, "check_inputs", lambda *a: None)
    monkeypatch.setattr(val, "validate", fake_validate)
    out = tmp_path / "choice.json"
    assert val.main(["a.msgpack", "b.msgpack", "--incumbent", "inc.msgpack",
                     "--out", str(out)]) == 0
    assert seen["paths"] == ["a.msgpack", "b.msgpack", "inc.msgpack"]
    printed = capsys.readouterr().out.strip().splitlines()
    assert len(printed) == 4 and printed[-1].startswith("choice: b.msgpack (score 0.673")
    written = json.loads(out.read_text())
    assert written["choice"] == "b.msgpack"
    assert [r["controller"] for r in written["candidates"]] == ["a.msgpack", "b.msgpack"]
    assert val.main(["a.msgpack", "--incumbent", "inc.msgpack"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith("choice: none")


def test_the_incumbent_as_a_candidate_is_one_error_naming_it(capsys, monkeypatch,
                                                               keep_xla_flags):
    monkeypatch.setattr(val, "check_inputs", lambda *a: None)
    assert val.main(["a.msgpack", "--incumbent", "a.msgpack"]) == 2
    assert "--incumbent" in capsys.readouterr().err


def test_the_rule_on_the_teacher_confirmation_picks_the_teacher_snapshot():
    """train/data/teacher_confirmation.json, seed 20261224: the candidates and the controller
    then in use as validated; the rule picks the snapshot that became
    teacher_controller.msgpack."""
    from train.controller import DATA_DIR

    rows = json.loads((DATA_DIR / "teacher_confirmation.json").read_text())
    day = [r for r in rows if r["seed"] == 20261224]
    incumbent = next(r for r in day if r["controller"].endswith("batch128_controller.msgpack"))
    candidates = [r for r in day if r is not incumbent]
    choice = val.choose(candidates, incumbent)
    assert choice["controller"] == "RUN3/snapshots/iter00025000_seed2.msgpack"
    assert max(candidates, key=val.score) is not choice  # the higher score collides more
    teacher = json.loads((DATA_DIR / "teacher_controller.json").read_text())["command"]
    assert "cautious_town_guide_w3" in teacher  # the run those snapshots came from


def _check_confirmation(name: str, incumbent: str, snapshot: str, kept: str,
                        iteration_seed: tuple[int, int], recipe: str) -> None:
    """train/data/`name`: on validation seeds 20261223 and 20261224 the rule, applied to the
    candidates and the `incumbent` as validated there, picks `snapshot`, the file's own
    recorded choice is that one, and its copy `kept` (a controller JSON in train/data) is
    that iteration and seed of a run of `recipe`."""
    from train.controller import DATA_DIR

    days = json.loads((DATA_DIR / name).read_text())
    assert sorted(d["seed"] for d in days) == [20261223, 20261224]
    for day in days:
        assert day["incumbent"]["controller"] == incumbent
        choice = val.choose(day["candidates"], day["incumbent"])
        assert choice["controller"] == day["choice"] == snapshot
    meta = json.loads((DATA_DIR / kept).read_text())
    assert (meta["iteration"], meta["seed_index"]) == iteration_seed
    assert recipe in meta["command"]


def test_the_rule_on_the_yield_confirmation_picks_the_yield_snapshot():
    """yield_confirmation.json picks the snapshot that became yield_controller.msgpack (the
    stage 3 whose town teacher is the cautious driver)."""
    _check_confirmation("yield_confirmation.json", "train/data/teacher_controller.msgpack",
                        "RUN4/snapshots/iter00015000_seed1.msgpack", "yield_controller.json",
                        (15000, 1), "town_stage3_yield.json")


def test_the_rule_on_the_lookahead_confirmation_picks_the_lookahead_snapshot():
    """lookahead_confirmation.json picks the snapshot that became
    lookahead_controller.msgpack (the stage 3 with the look-ahead's brakes in the town)."""
    _check_confirmation("lookahead_confirmation.json", "train/data/yield_controller.msgpack",
                        "RUN5/snapshots/iter00015000_seed2.msgpack", "lookahead_controller.json",
                        (15000, 2), "town_stage3_cautious_lookahead.json")


def test_the_shipped_confirmation_chose_the_shipped_snapshot():
    """confirmation.json: on seed 20261223 the rule picks the snapshot that was copied to
    controller.msgpack; on seed 20261224, where two candidates were confirmed, both collide
    in fewer town runs and 3-way episodes than the incumbent, and the shipped one collides
    in the fewest over the two seeds (the rule picks the other there, by score)."""
    from train.controller import DATA_DIR

    shipped = "RUN6/snapshots/iter00010000_seed1.msgpack"
    days = {d["seed"]: d for d in json.loads((DATA_DIR / "confirmation.json").read_text())}
    assert sorted(days) == [20261223, 20261224]
    for day in days.values():
        assert day["incumbent"]["controller"] == "train/data/lookahead_controller.msgpack"
        assert all(c["seed"] == day["incumbent"]["seed"] for c in day["candidates"])
        assert val.choose(day["candidates"], day["incumbent"])["controller"] == day["choice"]
    assert days[20261223]["choice"] == shipped
    assert days[20261224]["choice"] != shipped
    collided = val.collided
    second = days[20261224]
    assert all(collided(c) < collided(second["incumbent"]) for c in second["candidates"])
    both = [c["controller"] for c in second["candidates"]]
    total = {name: sum(collided(c) for d in days.values() for c in d["candidates"]
                       if c["controller"] == name) for name in both}
    assert min(total, key=total.get) == shipped
    meta = json.loads((DATA_DIR / "controller.json").read_text())
    assert (meta["iteration"], meta["seed_index"]) == (10000, 1)
    assert "town_stage3_brake_margin.json" in meta["command"]
