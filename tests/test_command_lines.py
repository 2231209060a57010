"""Every command line refuses a bad path at the boundary: one line on stderr that names the
option and the path, exit status 2, and nothing written (the folder is as it was)."""

from __future__ import annotations

import importlib
import os

import pytest

# (command module, argv with {d} for the test's folder, fragments the one error line holds)
CASES = [
    ("train.__main__", ["--config", "{d}/missing.json", "--out", "{d}/run"],
     ["--config", "{d}/missing.json", "no such file"]),
    ("train.__main__", ["--config", "{d}", "--out", "{d}/run"], ["--config", "is a folder"]),
    ("train.__main__", ["--config", "{d}/bad.json", "--out", "{d}/run"],
     ["--config", "{d}/bad.json", "not valid JSON"]),
    ("train.__main__", ["--config", "{d}/list.json", "--out", "{d}/run"],
     ["--config", "{d}/list.json", "JSON object"]),
    ("train.__main__", ["--out", "{d}/typo", "--resume"], ["--out", "{d}/typo", "no such folder"]),
    ("train.__main__", ["--out", "{d}/empty", "--resume"],
     ["--resume", "{d}/empty/checkpoints", "no checkpoint"]),
    ("train.__main__", ["--resume"], ["--resume", "--out"]),
    ("train.__main__", ["--out", "{d}/file.txt"], ["--out", "{d}/file.txt", "not a folder"]),
    ("train.__main__", ["--out", "{d}/file.txt/run"], ["--out", "{d}/file.txt", "cannot create"]),
    ("train.__main__", ["--out", "{d}/run", "--export", "{d}/file.txt/c.msgpack"],
     ["--export", "{d}/file.txt", "cannot write"]),
    ("train.__main__", ["--out", "{d}/run", "--export", "{d}"], ["--export", "is a folder"]),
    ("train.__main__", ["--out", "{d}/run", "--init-controller", "{d}/missing.msgpack"],
     ["--init-controller", "{d}/missing.msgpack", "no such file"]),
    ("eval.__main__", ["--town", "{d}/missing.json", "--out", "{d}/res"],
     ["--town", "{d}/missing.json", "no such file"]),
    ("eval.__main__", ["--bn", "{d}", "--out", "{d}/res"], ["--bn", "is a folder"]),
    ("eval.__main__", ["--demand", "{d}/bad.json", "--out", "{d}/res"], ["--demand", "bad.json"]),
    ("eval.__main__", ["--out", "{d}/file.txt"], ["--out", "{d}/file.txt", "not a folder"]),
    ("eval.__main__", ["--out", "{d}/file.txt/res"], ["--out", "cannot create"]),
    ("eval.__main__", ["--checkpoint", "{d}/missing.msgpack", "--out", "{d}/res"],
     ["--checkpoint", "{d}/missing.msgpack"]),
    ("eval.__main__", ["online", "--out", "{d}/file.txt/res"], ["--out", "cannot create"]),
    ("eval.__main__", ["online", "--checkpoint", "{d}", "--out", "{d}/res"], ["--checkpoint"]),
    ("eval.__main__", ["render", "--checkpoint", "{d}/missing.msgpack", "--out", "{d}/res"],
     ["--checkpoint", "{d}/missing.msgpack"]),
    ("eval.__main__", ["render", "--driver", "rule", "--checkpoint", "{d}/c.msgpack"],
     ["--checkpoint", "--driver dqn"]),
    ("eval.__main__", ["render", "--out", "{d}/file.txt"], ["--out", "not a folder"]),
    ("eval.__main__", ["render", "--town", "{d}/missing.json", "--out", "{d}/res"],
     ["--town", "no such file"]),
    ("crowdsim.__main__", ["render", "--out", "{d}/file.txt"], ["--out", "not a folder"]),
    ("crowdsim.__main__", ["render", "--driver", "dqn", "--out", "{d}/res"],
     ["python -m eval render"]),
    ("crowdsim.__main__", ["simulate", "--town", "{d}"], ["--town", "is a folder"]),
    ("crowdsim.__main__", ["simulate", "--demand", "{d}/missing.json"],
     ["--demand", "no such file"]),
    ("crowdsim.distributed", ["--out", "{d}/file.txt/t.npz"], ["--out", "cannot write"]),
    ("crowdsim.distributed", ["--out", "{d}"], ["--out", "is a folder"]),
    ("train.select", ["{d}/missing"], ["run", "{d}/missing", "no such folder"]),
    ("train.select", ["{d}/file.txt"], ["run", "{d}/file.txt", "expected a folder"]),
    ("train.select", ["{d}/empty", "--export", "{d}/file.txt/c.msgpack"], ["--export"]),
    ("train.validate", ["{d}/missing.msgpack"], ["controller", "{d}/missing.msgpack"]),
    ("train.validate", ["{d}/empty", "--seed", "0"], ["--seed", "experiment"]),
    ("train.validate", ["{d}/empty", "--out", "{d}"], ["--out", "is a folder"]),
    ("train.evaluate", ["--controller", "{d}/missing.msgpack", "--episodes", "1"],
     ["--controller", "{d}/missing.msgpack", "no such file"]),
    ("train.evaluate", ["--controller", "{d}", "--episodes", "1"], ["--controller", "folder"]),
    ("train.diagnose", ["--out", "{d}/file.txt"], ["--out", "{d}/file.txt", "not a folder"]),
    ("train.diagnose", ["--out", "{d}/file.txt/res"], ["--out", "cannot create"]),
    ("train.diagnose", ["--checkpoint", "{d}/missing.msgpack", "--out", "{d}/res"],
     ["--checkpoint", "{d}/missing.msgpack", "no such file"]),
    ("train.diagnose", ["--checkpoint", "{d}/empty", "--out", "{d}/res"],
     ["--checkpoint", "{d}/empty/controller.msgpack"]),
    ("train.diagnose", ["--paths", "Z", "--out", "{d}/res"], ["--paths", "'Z'"]),
    ("train.diagnose", ["--days", "Caturday", "--out", "{d}/res"], ["--days", "Caturday"]),
    ("train.diagnose", ["--seed", "0", "--out", "{d}/res"], ["--seed", "experiment"]),
]


def _listing(root) -> list[str]:
    return sorted(os.path.relpath(os.path.join(d, f), root)
                  for d, dirs, files in os.walk(root) for f in files + dirs)


@pytest.mark.parametrize("module, argv, fragments", CASES,
                         ids=[f"{m.split('.')[0]}:{' '.join(a)}" for m, a, _ in CASES])
def test_a_bad_path_fails_at_once_naming_the_option(module, argv, fragments, tmp_path, capsys,
                                                    monkeypatch):
    monkeypatch.chdir(tmp_path)  # a default output folder would land here, and be seen
    (tmp_path / "file.txt").write_text("not a folder\n")
    (tmp_path / "bad.json").write_text("{bad")
    (tmp_path / "list.json").write_text("[1]")
    (tmp_path / "empty").mkdir()
    before = _listing(tmp_path)
    d = str(tmp_path)
    main = importlib.import_module(module).main
    try:
        code = main([a.format(d=d) for a in argv])
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    for fragment in fragments:
        assert fragment.format(d=d) in err, err
    assert _listing(tmp_path) == before
