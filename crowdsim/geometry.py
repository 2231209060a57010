"""Planar geometry kernels: frames, box/disc overlap, polylines.

All functions work on JAX or NumPy arrays and broadcast over leading axes. Positions are in
metres, angles in radians (counter-clockwise from +x).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def to_local(points, origin, yaw):
    """World points to the frame of a body at `origin` with heading `yaw`.

    points: f[..., 2] metres; origin: f[2]; yaw: scalar radians.
    Returns f[..., 2]: x along the heading (forward), y to the left.
    """
    d = points - origin
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def box_disc_overlap(local_xy, half_length, half_width, radius):
    """Whether discs overlap an axis-aligned box centred at the origin of their frame.

    local_xy: f[..., 2] disc centres in the box frame (metres); half_length, half_width: box
    half extents along x and y (metres); radius: disc radius (metres). Touching counts as overlap.
    Returns bool[...].
    """
    dx = jnp.maximum(jnp.abs(local_xy[..., 0]) - half_length, 0.0)
    dy = jnp.maximum(jnp.abs(local_xy[..., 1]) - half_width, 0.0)
    return dx * dx + dy * dy <= radius * radius


def box_disc_distance(local_xy, half_length, half_width):
    """Distance from points to an origin-centred axis-aligned box (0 inside). f[...] metres."""
    dx = jnp.maximum(jnp.abs(local_xy[..., 0]) - half_length, 0.0)
    dy = jnp.maximum(jnp.abs(local_xy[..., 1]) - half_width, 0.0)
    return jnp.sqrt(dx * dx + dy * dy)


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (a + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def polyline_length(points: np.ndarray) -> float:
    """Total length of a polyline f[N, 2] in metres."""
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))


def resample_polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    """Points every `spacing` metres along a polyline f[N, 2], both ends kept. f[M, 2]."""
    points = np.asarray(points, dtype=np.float64)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])  # repeated vertices carry no length
    points, seg = points[keep], seg[seg > 1e-9]
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(cum[-1] / spacing)), 1)
    s = np.linspace(0.0, cum[-1], n + 1)
    x = np.interp(s, cum, points[:, 0])
    y = np.interp(s, cum, points[:, 1])
    return np.stack([x, y], axis=1)


def point_polyline_distance(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Smallest distance (metres) from each point f[K, 2] to a polyline f[N, 2]. f[K]."""
    p = np.asarray(points, dtype=np.float64)[:, None, :]
    a = np.asarray(polyline, dtype=np.float64)[None, :-1, :]
    b = np.asarray(polyline, dtype=np.float64)[None, 1:, :]
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.min(np.linalg.norm(p - closest, axis=-1), axis=1)
