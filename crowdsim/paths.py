"""Paths given on a command line, checked at the boundary before any work is done.

Every command of the project (``python -m crowdsim``, ``python -m train``, ``python -m eval``,
...) checks its input files and output folders with these functions, so that a path that does
not exist, a folder where a file is expected or an output that cannot be written fails at once
with one line that names the option and the path, and nothing is written. None of them creates
or writes anything.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path


class UsageError(ValueError):
    """A bad command-line input; the message names the option and the value."""


class PathError(UsageError):
    """A command-line path that cannot serve its purpose; the message names the option."""


def input_file(option: str, path: str | Path) -> Path:
    """`path` as a readable regular file, or PathError naming `option` and the path."""
    p = Path(path)
    if not p.exists():
        raise PathError(f"{option}: no such file {str(p)!r}")
    if p.is_dir():
        raise PathError(f"{option}: {str(p)!r} is a folder, expected a file")
    try:
        with open(p, "rb"):
            pass
    except OSError as e:
        raise PathError(f"{option}: {str(p)!r} cannot be read ({e.strerror})") from None
    return p


def input_dir(option: str, path: str | Path) -> Path:
    """`path` as an existing folder, or PathError naming `option` and the path."""
    p = Path(path)
    if not p.exists():
        raise PathError(f"{option}: no such folder {str(p)!r}")
    if not p.is_dir():
        raise PathError(f"{option}: {str(p)!r} is a file, expected a folder")
    return p


def output_dir(option: str, path: str | Path) -> Path:
    """`path` as a folder that exists and is writable, or can be created; else PathError."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise PathError(f"{option}: {str(p)!r} exists and is not a folder")
        if not os.access(p, os.W_OK | os.X_OK):
            raise PathError(f"{option}: folder {str(p)!r} is not writable")
        return p
    _creatable(option, p)
    return p


def output_file(option: str, path: str | Path) -> Path:
    """`path` as a file that can be written (its folder exists and is writable, or can be
    created; the path is not a folder), else PathError."""
    p = Path(path)
    if p.is_dir():
        raise PathError(f"{option}: {str(p)!r} is a folder, expected a file")
    if p.parent.exists():
        if not p.parent.is_dir():
            raise PathError(f"{option}: cannot write {str(p)!r}: {str(p.parent)!r} is not a folder")
        if not os.access(p.parent, os.W_OK | os.X_OK):
            raise PathError(f"{option}: cannot write {str(p)!r}: folder {str(p.parent)!r} "
                            "is not writable")
        return p
    _creatable(option, p.parent)
    return p


def _creatable(option: str, p: Path) -> None:
    """PathError unless the missing folder `p` can be created (its nearest existing ancestor is
    a writable folder)."""
    ancestor = p.parent  # "." ends the walk of a relative path, "/" of an absolute one
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise PathError(f"{option}: cannot create {str(p)!r}: {str(ancestor)!r} is not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise PathError(f"{option}: cannot create {str(p)!r}: folder {str(ancestor)!r} "
                        "is not writable")


def check_or_exit(check, option: str, path: str | Path) -> Path:
    """For a command's main: ``check(option, path)`` (one of the checks above), or its one-line
    error on stderr and exit status 2."""
    try:
        return check(option, path)
    except PathError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
