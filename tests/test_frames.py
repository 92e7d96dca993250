"""Environment units <-> world metres, and MuJoCo's (w, x, y, z) <-> rerun's (x, y, z, w) quaternions."""

import mujoco
import numpy as np
import pytest

from mjtestbed.flight.frames import WorldFrame, wxyz_to_xyzw, xyzw_to_wxyz


def test_world_frame_round_trip_and_altitude():
    frame = WorldFrame(scale=2.0, altitude=1.5)
    q = np.array([[0.0, 0.0], [1.0, 0.5], [0.25, 1.0]])
    world = frame.to_world(q)
    assert world.shape == (3, 3) and np.allclose(world[:, 2], 1.5)
    assert np.allclose(world[1], [2.0, 1.0, 1.5])
    assert np.allclose(frame.to_env(world), q)
    assert np.allclose(frame.to_world(q, z=0.0)[:, 2], 0.0)
    with pytest.raises(ValueError, match="world.scale"):
        WorldFrame(scale=0.0)


def test_quaternion_order_against_mujoco_rotation():
    rng = np.random.default_rng(0)
    for _ in range(5):
        wxyz = rng.normal(size=4)
        wxyz /= np.linalg.norm(wxyz)
        xyzw = wxyz_to_xyzw(wxyz)
        assert np.array_equal(xyzw_to_wxyz(xyzw), wxyz)
        # the rotation MuJoCo builds from (w, x, y, z) equals the one built from (x, y, z, w) by the
        # textbook formula with the scalar last
        matrix = np.zeros(9)
        mujoco.mju_quat2Mat(matrix, wxyz)
        x, y, z, w = xyzw
        expected = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])
        assert np.allclose(matrix.reshape(3, 3), expected)
    batch = rng.normal(size=(7, 2, 4))
    assert np.array_equal(xyzw_to_wxyz(wxyz_to_xyzw(batch)), batch)
