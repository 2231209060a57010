"""benchmarks/profile_step.py: its HLO source-line table and its self-time sums, on a
function and a trace made by hand."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import profile_step  # noqa: E402


def _sine_of_sum(x):
    total = jnp.sum(x, axis=-1)
    return jnp.sin(total)  # the line the sine's instruction must name


def test_instructions_map_to_their_source_lines():
    compiled = jax.jit(_sine_of_sum).lower(jnp.ones((4, 8))).compile()
    lines = profile_step.source_lines(compiled.as_text())
    here = str(Path(__file__).resolve().relative_to(profile_step.ROOT))
    sine_line = _sine_of_sum.__code__.co_firstlineno + 2
    found = {(path, func, line) for path, func, line in lines.values()}
    assert (here, "_sine_of_sum", sine_line) in found
    assert all(line > 0 for _, _, line in lines.values())


def test_self_times_subtract_nested_kernels():
    events = [
        {"ph": "X", "pid": 1, "tid": 1, "ts": 0.0, "dur": 10.0, "name": "while.1"},
        {"ph": "X", "pid": 1, "tid": 1, "ts": 1.0, "dur": 3.0, "name": "fusion.a"},
        {"ph": "X", "pid": 1, "tid": 1, "ts": 5.0, "dur": 2.0, "name": "fusion.a"},
        {"ph": "X", "pid": 1, "tid": 1, "ts": 12.0, "dur": 4.0, "name": "fusion.b"},
        {"ph": "X", "pid": 1, "tid": 2, "ts": 2.0, "dur": 1.5, "name": "fusion.b"},
        {"ph": "X", "pid": 1, "tid": 1, "ts": 0.0, "dur": 30.0, "name": "python frame"},
    ]
    got = profile_step.self_times(events, {"while.1", "fusion.a", "fusion.b"})
    # while.1: 10 less its two nested fusions (5); fusion.b on two threads: 4 + 1.5
    assert got == {"while.1": 5.0, "fusion.a": 5.0, "fusion.b": 5.5}
