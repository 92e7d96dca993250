"""The compiled nearest-waypoint assignment and per-cell sums against plain numpy and scipy."""

import numpy as np
import pytest
import scipy.sparse
from scipy.spatial import cKDTree

from mjtestbed.planning.cells import SparseBasis, assign, assign_plain
from mjtestbed.planning.coverage import QuadratureGrid, basis_moments
from mjtestbed.planning.field import grid_centres, paper_basis
from mjtestbed.planning.paths import zigzag_paths


def waypoint_sets():
    rng = np.random.default_rng(7)
    yield "random", rng.uniform(0, 1, size=(88, 2))
    yield "one", np.array([[0.3, 0.6]])
    yield "clustered", 0.5 + 0.01 * rng.standard_normal(size=(40, 2))  # every bucket but one empty
    yield "on the boundary", np.array([[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0], [0.5, 1.0]])
    # the zig-zag's waypoints sit symmetrically: many grid points are equidistant from two
    yield "zigzag", np.concatenate(zigzag_paths(2, 44, crossings=5))
    yield "duplicates", np.repeat(rng.uniform(0, 1, size=(10, 2)), 3, axis=0)
    yield "on grid points", grid_centres(10)[::3]
    # a swarm's many waypoints (more buckets than the points need: the candidates come from nearby buckets)
    yield "swarm", rng.uniform(0, 1, size=(320, 2))
    yield "swarm on a lattice", grid_centres(20)  # 400 waypoints, every grid point on a tie


@pytest.mark.parametrize("name, waypoints", list(waypoint_sets()), ids=[n for n, _ in waypoint_sets()])
def test_assignment_equals_brute_force_including_ties(name, waypoints):
    points = grid_centres(100)
    labels, squared = assign(points, waypoints)
    plain_labels, plain_squared = assign_plain(points, waypoints)
    assert np.array_equal(labels, plain_labels)  # ties to the lower index, as argmin
    assert np.array_equal(squared, plain_squared)


def test_assignment_distances_agree_with_a_kd_tree():
    rng = np.random.default_rng(3)
    waypoints, points = rng.uniform(0, 1, size=(200, 2)), rng.uniform(0, 1, size=(5000, 2))
    distance, _ = cKDTree(waypoints).query(points)
    _, squared = assign(points, waypoints)
    assert np.allclose(np.sqrt(squared), distance, rtol=0, atol=1e-15)


def test_moments_equal_sparse_matrix_products():
    """The per-cell sums against the former scipy implementation (assignment matrix times values)."""
    basis = paper_basis()
    grid = QuadratureGrid.build(basis, 100)
    waypoints = np.random.default_rng(4).uniform(0, 1, size=(60, 2))
    moments = basis_moments(grid, waypoints, sensing_weight=150.0)
    labels, squared = assign_plain(grid.points, waypoints)
    weight = 150.0 * grid.cell_area
    assign_matrix = scipy.sparse.csr_matrix((np.full(len(labels), weight), (labels, np.arange(len(labels)))),
                                            shape=(len(waypoints), len(labels)))
    values = grid.basis_values
    assert np.allclose(moments.mass, assign_matrix @ values, rtol=1e-12, atol=1e-12)
    assert np.allclose(moments.first[..., 0], assign_matrix @ (values * grid.points[:, [0]]), rtol=1e-12, atol=1e-12)
    assert np.allclose(moments.first[..., 1], assign_matrix @ (values * grid.points[:, [1]]), rtol=1e-12, atol=1e-12)
    assert np.allclose(moments.second_about, assign_matrix @ (values * squared[:, None]), rtol=1e-12, atol=1e-12)


def test_sparse_basis_keeps_every_nonzero_value():
    values = paper_basis()(grid_centres(30))
    sparse = SparseBasis(values)
    dense = np.zeros_like(values)
    for g in range(len(values)):
        span = slice(sparse.starts[g], sparse.starts[g + 1])
        dense[g, sparse.index[span]] = sparse.value[span]
    assert np.array_equal(dense, values)
    assert len(sparse.value) < values.size / 4  # truncation makes it worth it


def test_non_finite_or_missing_waypoints_are_refused():
    points = grid_centres(10)
    for bad in (np.zeros((0, 2)), np.array([[0.5, np.nan]])):
        with pytest.raises(ValueError, match="waypoint"):
            assign(points, bad)


def test_assignment_equals_brute_force_on_many_random_layouts():
    rng = np.random.default_rng(11)
    for trial in range(150):
        n = int(rng.integers(1, 150 if trial % 3 else 500))
        centre, spread = rng.uniform(0, 1, 2), rng.choice([0.01, 0.1, 1.0])
        waypoints = np.clip(centre + spread * rng.standard_normal((n, 2)), 0, 1)
        points = rng.uniform(0, 1, size=(int(rng.integers(1, 3000)), 2))
        labels, squared = assign(points, waypoints)
        plain_labels, plain_squared = assign_plain(points, waypoints)
        assert np.array_equal(labels, plain_labels), trial
        assert np.array_equal(squared, plain_squared), trial


def test_a_grid_keeps_its_point_buckets_and_assigns_as_without_them():
    grid = QuadratureGrid.build(paper_basis(), 60)
    rng = np.random.default_rng(3)
    for n in (1, 44, 320):
        waypoints = rng.uniform(0, 1, size=(n, 2))
        kept = assign(grid.points, waypoints, point_buckets=grid.point_buckets)
        fresh = assign(grid.points, waypoints)
        assert all(np.array_equal(a, b) for a, b in zip(kept, fresh))
        assert all(np.array_equal(a, b) for a, b in zip(kept, assign_plain(grid.points, waypoints)))
    assert len(grid.point_buckets.__self__.__dict__["_point_buckets"]) >= 2  # one per bucket count
    assert not grid.points.flags.writeable
