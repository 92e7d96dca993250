"""The waypoint law (11)-(14) and the gate (16)."""

import numpy as np
import pytest

from mjtestbed.planning.informative import (
    WaypointGate,
    neighbour_pull,
    waypoint_control,
)


def test_law_in_a_static_region_is_pure_neighbour_averaging():
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    u = waypoint_control(path, np.zeros(4), path.copy(), gain=90.0, neighbour_weight=6.0)
    # beta = 2 W_n, so u = K (p_{i+1} + p_{i-1} - 2 p_i) / 2
    expected = 90.0 * (np.roll(path, -1, 0) + np.roll(path, 1, 0) - 2 * path) / 2
    assert np.allclose(u, expected)


def test_law_moves_a_heavy_cell_towards_its_centroid():
    path = np.array([[0.2, 0.2], [0.4, 0.2], [0.3, 0.4]])
    centroid = path + np.array([[0.05, 0.0], [0.0, 0.0], [0.0, 0.0]])
    mass = np.array([1e6, 0.0, 0.0])
    u = waypoint_control(path, mass, centroid, gain=1.0, neighbour_weight=6.0)
    assert u[0] == pytest.approx([0.05, 0.0], abs=1e-4)  # beta ~ M: u -> K e


def test_neighbour_pull_of_a_regular_polygon_points_inwards():
    angles = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    path = 0.5 + 0.3 * np.stack([np.cos(angles), np.sin(angles)], 1)
    pull = neighbour_pull(path, 1.0)
    assert np.all(np.einsum("ij,ij->i", pull, path - 0.5) < 0)


def test_gate_closes_on_harm_and_reopens_with_dwell():
    gate = WaypointGate(2, dwell=0.009)
    u = np.array([[1.0, 0.0], [1.0, 0.0]])
    helpful = np.array([[1.0, 0.0], [1.0, 0.0]])
    harmful = np.array([[-1.0, 0.0], [1.0, 0.0]])
    assert gate.update(0.00, helpful, u).tolist() == [1, 1]
    assert gate.update(0.01, harmful, u).tolist() == [0, 1]  # waypoint 0 would lower S: stopped
    assert gate.update(0.02, harmful, u).tolist() == [0, 1]
    assert gate.update(0.03, helpful, u).tolist() == [1, 1]  # switched up at t = 0.03
    # within the dwell time after switching up, the gate stays up even when harmful
    assert gate.update(0.035, harmful, u).tolist() == [1, 1]
    assert gate.update(0.045, harmful, u).tolist() == [0, 1]
