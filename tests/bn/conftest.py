"""Fixtures for the bn tests: float64 JAX on demand, restored afterwards."""

import contextlib

import jax
import pytest


@contextlib.contextmanager
def _x64_set_to(value: bool):
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", value)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", old)


@pytest.fixture
def x64():
    """Enable jax_enable_x64 for one test, restoring the previous value afterwards."""
    with _x64_set_to(True):
        yield


@pytest.fixture
def no_x64():
    """Run one test with jax_enable_x64 off (the default), restoring it afterwards."""
    with _x64_set_to(False):
        yield
