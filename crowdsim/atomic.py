"""Atomic file writes: write a temporary file in the target folder, then rename it into place,
so an interrupted run never leaves a half-written result.

The temporary file is hidden (``.NAME.partial-PID-XXXX.SUFFIX``) and removed when the write
fails, is interrupted (Ctrl-C) or the command is terminated (SIGTERM, once
:func:`exit_on_sigterm` is installed, as every command line of the project does). A process
killed outright (SIGKILL) cannot clean up: its partial file is removed by the next write of the
same path, which sees that the process that made it is gone.
"""

from __future__ import annotations

import contextlib
import os
import signal
import tempfile
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path next to `path`; on success it replaces `path` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_orphans(path)
    fd, tmp = tempfile.mkstemp(prefix=f"{_partial_prefix(path)}{os.getpid()}-",
                               suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _partial_prefix(path: Path) -> str:
    return f".{path.name}.partial-"


def _remove_orphans(path: Path) -> None:
    """Delete partial files of `path` left by processes that no longer run (killed mid-write)."""
    prefix = _partial_prefix(path)
    for tmp in path.parent.glob(f"{prefix}*"):
        pid = tmp.name[len(prefix):].split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def exit_on_sigterm() -> None:
    """Turn SIGTERM into SystemExit(143), so that a terminated command unwinds like Ctrl-C:
    its atomic writes remove their temporary files and nothing half-written is left."""

    def handler(signum, frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)


def write_text(path: str | Path, text: str) -> None:
    """Write `text` to `path` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def save_figure(fig, path: str | Path, **kwargs) -> None:
    """Save a matplotlib figure atomically (format from the suffix of `path`)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", **kwargs)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def enable_compilation_cache() -> None:
    """Keep compiled XLA programs on disk between command-line runs (set RISKAWARE_JAX_CACHE=0
    to switch off, or to a folder to move it; default ~/.cache/riskaware-jax)."""
    import jax

    where = os.environ.get("RISKAWARE_JAX_CACHE", str(Path.home() / ".cache" / "riskaware-jax"))
    if where in ("", "0"):
        return
    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
