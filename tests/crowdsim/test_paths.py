"""Command-line paths checked at the boundary (crowdsim/paths.py): the verdict follows from what
is on disk, the message names the option and the path, and nothing is ever created."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdsim.paths import PathError, input_dir, input_file, output_dir, output_file

NAMES = st.sampled_from(["a", "b", "c"])


def _listing(root) -> list[str]:
    return sorted(os.path.relpath(os.path.join(d, f), root)
                  for d, dirs, files in os.walk(root) for f in files + dirs)


@settings(max_examples=60, deadline=None)
@given(parts=st.lists(NAMES, min_size=1, max_size=4), file_at=st.integers(-1, 4),
       dir_at=st.integers(-1, 4))
def test_output_dir_is_refused_exactly_when_a_file_blocks_it(parts, file_at, dir_at):
    """Build folders up to depth `dir_at` and a file at depth `file_at` along `parts`; the
    output folder is refused iff a file sits at or above it, and nothing is created."""
    with tempfile.TemporaryDirectory() as root:
        root = Path(root)
        made = root
        blocked = False
        for depth, name in enumerate(parts):
            made = made / name
            if depth == file_at:
                made.write_text("x")
                blocked = True
                break
            if depth <= dir_at:
                made.mkdir()
            else:
                break
        target = root.joinpath(*parts)
        before = _listing(root)
        if blocked:
            with pytest.raises(PathError, match="^--out: ") as e:
                output_dir("--out", target)
            assert str(target) in str(e.value)
        else:
            assert output_dir("--out", target) == target
        assert _listing(root) == before


def test_input_file_and_dir_name_what_is_wrong(tmp_path):
    (tmp_path / "f.json").write_text("{}")
    assert input_file("--config", tmp_path / "f.json") == tmp_path / "f.json"
    assert input_dir("--out", tmp_path) == tmp_path
    for check, path, words in [
        (input_file, tmp_path / "missing.json", "no such file"),
        (input_file, tmp_path, "is a folder, expected a file"),
        (input_dir, tmp_path / "missing", "no such folder"),
        (input_dir, tmp_path / "f.json", "is a file, expected a folder"),
        (output_file, tmp_path, "is a folder, expected a file"),
        (output_file, tmp_path / "f.json" / "c.msgpack", "is not a folder"),
    ]:
        with pytest.raises(PathError) as e:
            check("--opt", path)
        msg = str(e.value)
        assert msg.startswith("--opt: ") and words in msg and str(path) in msg, msg
