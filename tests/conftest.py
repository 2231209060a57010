"""Shared pytest setup: keep JAX on the CPU and quiet during tests."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
