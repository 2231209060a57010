import csv
import json

import numpy as np
import pytest
from PIL import Image

import eval.experiment
from crowdsim.atomic import atomic_path, write_text
from eval.__main__ import config_from_args, main
from eval.config import ConfigError


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--runs", "0"], "--runs"),
        (["--seed", "-1"], "--seed"),
        (["--weather", "snow"], "--weather"),
        (["--w1", "-5"], "--w1"),
        (["--w1", "nan"], "--w1"),
        (["--bn", "/no/such.bif"], "--bn"),
        (["--town", "/no/such.json"], "--town"),
        (["--bootstrap", "0"], "--bootstrap"),
        (["--risk-driver", "human"], "--risk-driver"),
        (["--compare-runs", "0"], "--compare-runs"),
        (["--runs", "5", "--compare-runs", "6"], "--compare-runs"),
        (["--checkpoint", "/no/such/controller.msgpack"], "--checkpoint"),
        (["--decision-frames", "0"], "--decision-frames.*0"),
        (["--decision-frames", "4"], "--decision-frames.*15.*4"),
    ],
)
def test_bad_options_name_the_option(argv, fragment):
    with pytest.raises(ConfigError, match=fragment):
        config_from_args(argv)


def test_bad_files_fail_before_any_simulation(tmp_path, monkeypatch, capsys):
    def forbidden(*a, **k):
        raise AssertionError("simulation started despite a bad option")

    monkeypatch.setattr(eval.experiment, "run_experiment", forbidden)
    bad_town = tmp_path / "town.json"
    bad_town.write_text('{"start": [0, 0]}')
    assert main(["--town", str(bad_town), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--town" in err and "end" in err
    bad_bn = tmp_path / "net.bif"
    bad_bn.write_text("network x {}\nvariable Foo { type discrete [ 2 ] { a, b }; }\n"
                      "probability ( Foo ) { table 0.5, 0.5; }\n")
    assert main(["--bn", str(bad_bn), "--out", str(tmp_path / "o")]) == 2
    assert "--bn" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_atomic_write_leaves_the_old_file_on_failure(tmp_path):
    target = tmp_path / "a.txt"
    write_text(target, "old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_end_to_end_outputs_exist_and_parse(tmp_path):
    out = tmp_path / "results"
    from train.controller import DEFAULT_CONTROLLER

    argv = ["--runs", "2", "--bootstrap", "20", "--out", str(out), "--checkpoint",
            str(DEFAULT_CONTROLLER)]
    assert main(argv) == 0
    rows = list(csv.DictReader((out / "risk.csv").open()))
    assert len(rows) == 147
    for col in ("path", "day", "time", "risk_mean", "risk_se", "risk_normalized", "near_mean",
                "collisions", "duration_s"):
        assert col in rows[0]
    assert {r["path"] for r in rows} == {"A", "B", "C"}
    for p in "ABC":
        total = sum(float(r["risk_normalized"]) for r in rows if r["path"] == p)
        assert total == pytest.approx(1.0, abs=1e-4)
    folds = list(csv.DictReader((out / "folds.csv").open()))
    assert len(folds) == 49 + 21 + 21
    acc = json.loads((out / "accuracy.json").read_text())
    assert set(acc) == {"path", "day", "time"}
    for e, n in (("path", 49), ("day", 21), ("time", 21)):
        a = acc[e]
        assert a["folds"] == n and 0.0 <= a["ci_low"] <= a["ci_high"] <= 1.0
        correct = sum(f["correct"] == "True" for f in folds if f["experiment"] == e)
        assert a["accuracy"] == pytest.approx(correct / n)
    report = (out / "report.md").read_text()
    assert "98%" in report and "which path?" in report and "Resolved configuration" in report
    for png in ("normalized_risk.png", "town.png", "accuracy_vs_runs.png"):
        with Image.open(out / png) as im:
            assert im.size[0] > 300
    assert json.loads((out / "config.json").read_text())["runs"] == 2
    # Every run was driven by the learned controller; its report is a view of those runs.
    driving = json.loads((out / "driving.json").read_text())
    chosen = set()
    for f in folds:
        cell = {a: f[a] for a in ("path", "day", "time")} | {f["experiment"]: f["predicted"]}
        chosen.add(f"{cell['path']} {cell['day']} {cell['time']}")
    assert set(driving["chosen"]) == chosen
    assert driving["primary"] == "dqn" and set(driving["drivers"]) == {"dqn"}
    dqn = driving["drivers"]["dqn"]
    label = {(r["path"], r["day"], r["time"]): r for r in rows}
    in_chosen = [r for r in rows if f"{r['path']} {r['day']} {r['time']}" in chosen]
    for stats, part in ((dqn["all_runs"], rows), (dqn["chosen_traversals"], in_chosen)):
        assert stats["runs"] == 2 * len(part)
        assert stats["collisions"] == sum(int(r["collisions"]) for r in part)
        assert stats["runs_with_collision"] == sum(int(r["runs_with_collision"]) for r in part)
        assert stats["timeouts"] == sum(int(r["stalled_runs"]) for r in part)
    listed = {(x["path"], x["day"], x["time"]): x for x in dqn["collision_runs"]}
    assert set(listed) == {k for k, r in label.items() if int(r["collisions"]) > 0}
    for k, x in listed.items():
        assert sum(x["collisions"]) == int(label[k]["collisions"])
        assert len(x["runs"]) == int(label[k]["runs_with_collision"])
    assert "zero collisions" in report
    # the replay command of a run with a collision, or "none." when no run had one
    assert ("python -m eval render" in report) == bool(dqn["collision_runs"])
    assert ("Runs with a collision, dqn driver: none." in report) == (not dqn["collision_runs"])

    # The table's runs are simulate_traversals' runs with the dqn driver and the same key ...
    import jax

    import crowdsim
    from crowdsim.render import record_run
    from crowdsim.rollout import run_key
    from eval.drivers import make_driver
    from eval.driving import subgrid

    town = crowdsim.load_town()
    grid = crowdsim.traversal_grid(town)
    idx = np.array([grid.index("A", "Mon", "07:00"), grid.index("C", "Sat", "19:00")])
    driver = make_driver("dqn")
    direct = crowdsim.simulate_traversals(jax.random.key(0), town, subgrid(grid, idx), 2,
                                          driver=driver, traversal_ids=idx)
    for i, t in enumerate(idx):
        r = rows[t]
        assert int(r["collisions"]) == int(direct.collisions[i].sum())
        assert float(r["duration_s"]) == pytest.approx(direct.duration_s[i].mean(), abs=1e-3)
    # ... and a listed run collides when replayed, as often as listed.
    if listed:
        (path, day, time), x = next(iter(listed.items()))
        key = run_key(jax.random.key(0), grid.index(path, day, time), x["runs"][0])
        rec = record_run(key, town, path, day, time, driver=driver, every=15)
        assert rec["collisions"] == x["collisions"][0] > 0
