"""Host data to device arrays without compiling anything.

``jnp.asarray(numpy_array)`` (and ``jnp.full``, ``jnp.zeros``) run as small compiled programs,
one per new shape and dtype, each taking tens of milliseconds to compile on a CPU; a copy with
``jax.device_put`` compiles nothing. Builders of scene and world data, which make many small
arrays once, use :func:`device_array`.
"""

from __future__ import annotations

import jax
import numpy as np


def device_array(x, dtype=None) -> jax.Array:
    """`x` (array-like, converted by NumPy to `dtype` when given) as an array on the default
    device; no program is compiled."""
    return jax.device_put(np.asarray(x, dtype))
