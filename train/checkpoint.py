"""Orbax checkpoints of the whole training state (params, target, optimiser, replay, keys, step).

Orbax writes each step into a temporary folder and renames it into place when complete, so a run
killed while saving leaves the previous checkpoint intact. PRNG keys are stored as their raw
``uint32`` data and re-wrapped on restore.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _to_saveable(tree):
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def _from_saved(saved, template):
    """The restored leaves as a fresh state's: keys re-wrapped, and every array uncommitted to
    a device (orbax commits what it restores, and jit compiles a committed argument into a
    different program, so a resumed run would compile its training chunk again)."""

    def leaf(s, t):
        s = jnp.asarray(np.asarray(s))
        return jax.random.wrap_key_data(s, impl=jax.random.key_impl(t)) if _is_key(t) else s

    return jax.tree.map(leaf, saved, template)


class Checkpointer:
    """Save/restore training states under ``directory`` (one sub-folder per step)."""

    def __init__(self, directory: str | Path, max_to_keep: int = 2, read_only: bool = False):
        """`read_only`: look at the checkpoints without creating or removing anything;
        otherwise the temporary folder of a save that was killed midway is removed here."""
        self.directory = Path(directory).absolute()
        # (orbax's own read_only option logs a warning on every use; not creating the folder
        # and not cleaning up is all the look needs)
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep, create=not read_only, cleanup_tmp_directories=not read_only)
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def latest_step(self) -> int | None:
        """The newest complete checkpoint's step, or None."""
        return self._manager.latest_step()

    def save(self, step: int, state) -> None:
        """Write `state` (any pytree) as checkpoint `step` and wait until it is complete."""
        self._manager.save(int(step), args=ocp.args.StandardSave(_to_saveable(state)))
        self._manager.wait_until_finished()

    def restore(self, template, step: int | None = None):
        """The checkpoint `step` (default: the latest) shaped like `template` (a state pytree)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"checkpoint: no checkpoint in {self.directory}")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _to_saveable(template))
        try:
            saved = self._manager.restore(int(step), args=ocp.args.StandardRestore(abstract))
        except ValueError as e:  # orbax: another tree structure, or other shapes
            first = " ".join(str(e).split())[:400]
            raise ValueError(
                f"checkpoint: step {step} in {self.directory} does not hold this trainer's "
                f"state (written by another version of the code or another config; start a "
                f"fresh run): {first}") from None
        return _from_saved(saved, template)

    def close(self) -> None:
        self._manager.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
