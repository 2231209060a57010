"""Shared pytest setup: keep JAX on the CPU; hypothesis without per-example deadlines (JAX
dispatch and compilation times vary on shared machines) and with a fixed seed in CI."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from hypothesis import settings  # noqa: E402

settings.register_profile("default", deadline=None, max_examples=50)
settings.register_profile("ci", deadline=None, max_examples=50, derandomize=True)
settings.load_profile("ci" if os.environ.get("CI") else "default")
