"""Checkpoints (train/checkpoint.py): a save killed midway leaves nothing the next run sees, and
a look at a run folder writes nothing."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from train.checkpoint import Checkpointer


def test_a_killed_saves_temporary_folder_goes_and_a_look_changes_nothing(tmp_path):
    folder = tmp_path / "checkpoints"
    with Checkpointer(folder) as ckpt:
        ckpt.save(3, {"w": jnp.arange(3.0)})
    # what orbax leaves when a process dies while it writes step 6
    (folder / "6.orbax-checkpoint-tmp-1234" / "w").mkdir(parents=True)
    before = sorted(p.name for p in folder.iterdir())
    with Checkpointer(folder, read_only=True) as look:
        assert look.latest_step() == 3
    assert sorted(p.name for p in folder.iterdir()) == before  # the look removed nothing
    with Checkpointer(folder) as ckpt:
        assert ckpt.latest_step() == 3
        restored = ckpt.restore({"w": jnp.zeros(3)})
    assert sorted(p.name for p in folder.iterdir()) == ["3"]
    np.testing.assert_array_equal(np.asarray(restored["w"]), [0.0, 1.0, 2.0])
    # a look at a folder that does not exist creates nothing
    with Checkpointer(tmp_path / "none", read_only=True) as look:
        assert look.latest_step() is None
    assert not (tmp_path / "none").exists()


def test_a_checkpoint_of_another_state_is_one_error_naming_the_checkpoint(tmp_path):
    """A state with a field the checkpoint lacks (a trainer that gained one), or another
    shape: one ValueError naming the checkpoint and what differs, not orbax's alone."""
    import pytest

    folder = tmp_path / "checkpoints"
    with Checkpointer(folder) as ckpt:
        ckpt.save(5, {"w": jnp.arange(3.0), "b": jnp.zeros(2)})
    with Checkpointer(folder) as ckpt:
        with pytest.raises(ValueError, match=r"checkpoint: step 5 in .*checkpoints does not "
                                             r"hold this trainer's state.*average"):
            ckpt.restore({"w": jnp.zeros(3), "b": jnp.zeros(2), "average": jnp.zeros(3)})
        with pytest.raises(ValueError, match=r"checkpoint: step 5 .*shape"):
            ckpt.restore({"w": jnp.zeros(4), "b": jnp.zeros(2)})
        np.testing.assert_array_equal(
            ckpt.restore({"w": jnp.zeros(3), "b": jnp.zeros(2)})["w"], np.arange(3.0))
