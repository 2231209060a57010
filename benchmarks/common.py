"""What the benchmark scripts share: a median wall time of a jitted call, the matmul rate,
and the machine."""

from __future__ import annotations

import os
import platform
import time

import jax
import numpy as np


def median_time(fn, *args, repeats: int) -> float:
    """Median seconds of ``fn(*args)`` over `repeats` calls, after one call that compiles."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def matmul_rate(n: int = 1024, repeats: int = 20) -> float:
    """FLOP/s of a jitted n x n float32 matmul on this machine (2 n^3 per product), from the
    median time of `repeats` products."""
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    return 2 * n**3 / median_time(jax.jit(jnp.dot), a, a, repeats=repeats)


def machine() -> dict:
    """Python, jax, CPU, cores, JAX devices and the load average now."""
    return {"python": platform.python_version(), "jax": jax.__version__,
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(), "devices": [str(d) for d in jax.devices()],
            "load_average": list(os.getloadavg())}
