"""The controller's action rule: greedy, or the fastest action within a Q-value tolerance."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from train.controller import (
    DEFAULT_CONTROLLER,
    check_q_tolerance,
    copy_controller,
    fastest_within,
    load_controller,
)


def _reference(q: np.ndarray, tol: float) -> np.ndarray:
    """NumPy, one row at a time: the last index whose value is >= max - tol (argmax at 0)."""
    out = []
    for row in q.reshape(-1, q.shape[-1]):
        if tol == 0.0:
            out.append(int(np.argmax(row)))
        else:
            out.append(max(i for i, v in enumerate(row) if v >= row.max() - tol))
    return np.array(out).reshape(q.shape[:-1])


@settings(max_examples=60, deadline=None)
@given(q=arrays(np.float32, st.tuples(st.integers(1, 5), st.just(4)),
                # XLA on the CPU flushes subnormals to zero (1e-45 == 0 there, not in NumPy)
                elements=st.floats(-5, 5, width=32, allow_subnormal=False)),
       tol=st.sampled_from([0.0, 0.1, 0.5, 1.2, 10.0]))
def test_fastest_within_matches_a_numpy_reference(q, tol):
    got = np.asarray(fastest_within(jnp.asarray(q), tol))
    np.testing.assert_array_equal(got, _reference(q, tol))
    # never slower than greedy; a tolerance above the spread always takes full throttle
    assert np.all(got >= np.argmax(q, -1))
    if tol > float(np.max(q.max(-1) - q.min(-1))):
        assert np.all(got == 3)


def test_hand_computed_cases():
    q = jnp.array([[1.0, 0.9, 0.5, 0.1], [0.0, 0.0, 0.0, 0.0], [2.0, 3.0, 2.2, 2.0]])
    np.testing.assert_array_equal(np.asarray(fastest_within(q, 0.0)), [0, 0, 1])
    np.testing.assert_array_equal(np.asarray(fastest_within(q, 0.15)), [1, 3, 1])
    np.testing.assert_array_equal(np.asarray(fastest_within(q, 0.8)), [2, 3, 2])


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), "fast", None])
def test_a_bad_tolerance_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="q_tolerance"):
        check_q_tolerance(bad)


def test_a_copied_controller_acts_by_its_tolerance(tmp_path):
    base = load_controller()
    dst = tmp_path / "tolerant.msgpack"
    copy_controller(DEFAULT_CONTROLLER, dst, q_tolerance=0.7)
    ctrl = load_controller(dst)
    assert ctrl.q_tolerance == 0.7
    assert json.loads(dst.with_suffix(".json").read_text())["q_tolerance"] == 0.7
    from crowdsim.observation import Observation

    n = base.obs_config.n_layers
    keys = jax.random.split(jax.random.key(3), 2)
    obs = Observation(grid=(jax.random.uniform(keys[0], (16, n, 40, 30)) < 0.02).astype(
        jnp.float32), speed=jax.random.uniform(keys[1], (16,), maxval=8.0))
    q = np.asarray(base.q_values(obs))
    np.testing.assert_array_equal(np.asarray(ctrl.act(obs)), _reference(q, 0.7))
    copy_controller(DEFAULT_CONTROLLER, dst, q_tolerance=-1.0)
    with pytest.raises(ValueError, match="q_tolerance"):
        load_controller(dst).act(obs)
    with pytest.raises(FileNotFoundError, match="no weights"):
        copy_controller(tmp_path / "missing.msgpack", dst)
