"""Shared pytest setup: keep JAX on the CPU; one persistent compilation cache for the whole run;
hypothesis without per-example deadlines (JAX dispatch and compilation times vary on shared
machines) and with a fixed seed in CI.

The cache (``.cache/jax-tests`` in the checkout, or ``RISKAWARE_JAX_CACHE``) is shared by the
pytest-xdist workers and by the command lines the tests start, so a program that several tests
compile (the env step, the engine, the Q-network) is compiled once per run on a fresh clone and
read back after that. A cached executable is the program XLA compiled: results are the same.

Most of the suite's time is compilation. Every JAX op run outside `jax.jit` compiles a program
of its own (tens of milliseconds each, once per shape and dtype, in every worker), so tests
build their inputs and run their checks in jitted functions, pass NumPy arrays to compiled
programs (``jnp.asarray`` of NumPy compiles a staging program per shape; ``jax.device_put`` does
not), and read results back with ``jax.device_get`` before slicing them.
"""

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
_CACHE = os.environ.setdefault(
    "RISKAWARE_JAX_CACHE", str(Path(__file__).resolve().parent.parent / ".cache" / "jax-tests")
)

import jax  # noqa: E402
from hypothesis import settings  # noqa: E402

if _CACHE not in ("", "0"):
    jax.config.update("jax_compilation_cache_dir", _CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.3)

settings.register_profile("default", deadline=None, max_examples=50)
settings.register_profile("ci", deadline=None, max_examples=50, derandomize=True)
settings.load_profile("ci" if os.environ.get("CI") else "default")


_PACKAGE_ORDER = ("train", "eval", "crowdsim", "bn")  # slowest tests on average first


def pytest_collection_modifyitems(config, items):
    """Run the packages with the longest tests first (each module's tests stay together and in
    order), so that the two xdist workers end together on short tests, not on one long one."""

    def package(item):
        parts = Path(str(item.fspath)).parts
        name = parts[parts.index("tests") + 1] if "tests" in parts else ""
        return _PACKAGE_ORDER.index(name) if name in _PACKAGE_ORDER else len(_PACKAGE_ORDER)

    items.sort(key=package)  # stable: the order within a package is kept
