import jax.numpy as jnp
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from crowdsim.geometry import (
    box_disc_distance,
    box_disc_overlap,
    point_polyline_distance,
    resample_polyline,
    to_local,
)

HL, HW, R = 2.25, 1.0, 0.3  # the car's half extents and a pedestrian's radius


def test_box_disc_overlap_hand_cases():
    pts = jnp.array(
        [
            [0.0, 0.0],  # centre
            [2.25 + 0.29, 0.0],  # just touching the front bumper
            [2.25 + 0.31, 0.0],  # just clear
            [0.0, 1.0 + 0.3],  # exactly touching the side
            [2.25 + 0.2, 1.0 + 0.2],  # corner: distance 0.283 < 0.3
            [2.25 + 0.22, 1.0 + 0.22],  # corner: distance 0.311 > 0.3
            [-5.0, 0.0],
        ]
    )
    got = np.asarray(box_disc_overlap(pts, HL, HW, R))
    assert got.tolist() == [True, True, False, True, True, False, False]
    d = np.asarray(box_disc_distance(pts, HL, HW))
    np.testing.assert_allclose(d[[0, 2, 4, 6]], [0.0, 0.31, np.hypot(0.2, 0.2), 2.75], atol=1e-6)


@given(st.floats(-10, 10), st.floats(-10, 10))
def test_overlap_agrees_with_distance(x, y):
    p = jnp.array([x, y], jnp.float32)
    d = float(box_disc_distance(p, HL, HW))
    if abs(d - R) > 1e-4:
        assert bool(box_disc_overlap(p, HL, HW, R)) == (d <= R)


@given(st.floats(-np.pi, np.pi), st.floats(-50, 50), st.floats(-50, 50))
def test_to_local_inverts_a_rigid_motion(yaw, x, y):
    origin = jnp.array([x, y], jnp.float32)
    rel = jnp.array([3.0, -1.5], jnp.float32)  # 3 m ahead, 1.5 m to the right
    world = origin + jnp.array(
        [np.cos(yaw) * 3.0 + np.sin(yaw) * 1.5, np.sin(yaw) * 3.0 - np.cos(yaw) * 1.5]
    )
    np.testing.assert_allclose(to_local(world, origin, yaw), rel, atol=1e-4)


def test_resample_polyline_keeps_ends_and_spacing():
    pts = np.array([[0, 0], [10, 0], [10, 5.5]], float)
    out = resample_polyline(pts, 1.0)
    assert np.allclose(out[0], pts[0]) and np.allclose(out[-1], pts[-1])
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert steps.max() <= 1.0 + 1e-9 and len(out) == 17
    assert np.allclose(point_polyline_distance(out, pts), 0.0, atol=1e-9)


def test_point_polyline_distance_hand_values():
    line = np.array([[0, 0], [10, 0]], float)
    pts = np.array([[5, 3], [-3, 4], [12, 0]], float)
    np.testing.assert_allclose(point_polyline_distance(pts, line), [3.0, 5.0, 2.0])
