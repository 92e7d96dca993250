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


def _fleet(seed, sizes):
    rng = np.random.default_rng(seed)
    paths = [rng.uniform(0, 1, (n, 2)) * 10.0 ** rng.uniform(-4, 0) for n in sizes]
    return paths, np.concatenate(paths)


@pytest.mark.parametrize("sizes", [(7,), (20,) * 16, (3, 9, 5, 44)])
def test_the_law_on_stacked_paths_has_the_bits_of_each_path_alone(sizes):
    # the planner runs (11)-(12) once on the fleet's stacked waypoints: the same numbers as per robot
    from mjtestbed.planning.informative import limit_waypoint_steps

    paths, stacked = _fleet(len(sizes), sizes)
    rng = np.random.default_rng(1)
    mass = np.where(rng.uniform(size=len(stacked)) < 0.3, 0.0, 10.0 ** rng.uniform(-3, 3, len(stacked)))
    centroid = stacked + rng.normal(scale=0.01, size=stacked.shape)
    u = waypoint_control(stacked, mass, centroid, gain=90.0, neighbour_weight=6.0, sizes=sizes)
    pull = neighbour_pull(stacked, 6.0, sizes)
    ends = np.cumsum(sizes)
    for path, start, end in zip(paths, ends - np.array(sizes), ends):
        alone = slice(start, end)
        assert np.array_equal(pull[alone], 6.0 * (np.roll(path, -1, 0) + np.roll(path, 1, 0) - 2 * path))
        alone_u = waypoint_control(path, mass[alone], centroid[alone], gain=90.0, neighbour_weight=6.0)
        assert np.array_equal(u[alone], alone_u)
    for max_step in (np.inf, 1e-3, 1e-1):  # no robot limited, some, all
        limited = limit_waypoint_steps(u, 0.01, max_step, sizes)
        for start, end in zip(ends - np.array(sizes), ends):
            one = u[start:end]
            largest = float(np.max(0.01 * np.linalg.norm(one, axis=1)))
            assert np.array_equal(limited[start:end], one * (max_step / largest) if largest > max_step else one)


def test_gate_decides_only_where_asked():
    gate = WaypointGate(3, dwell=0.0)
    u = np.ones((3, 2))
    harmful = -np.ones((3, 2))
    assert gate.update(0.01, harmful, u, where=np.array([True, False, True])).tolist() == [0, 1, 0]
    # waypoint 1 kept its state (up since t = 0); waypoints 0 and 2 reopen at t = 0.02
    assert gate.update(0.02, -harmful, u, where=np.array([True, False, True])).tolist() == [1, 1, 1]
    assert gate.switched_up.tolist() == [0.02, 0.0, 0.02]
