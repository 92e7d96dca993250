"""Voronoi moments against exact polygon integrals and finite differences."""

import numpy as np
import pytest

from mjtestbed.planning.coverage import BasisMoments, QuadratureGrid, basis_moments, cost
from mjtestbed.planning.field import Basis


def clip_half_plane(polygon, normal, offset):
    """Sutherland-Hodgman: keep the part of polygon (k, 2) where normal . x <= offset."""
    out = []
    for i in range(len(polygon)):
        a, b = polygon[i], polygon[(i + 1) % len(polygon)]
        da, db = normal @ a - offset, normal @ b - offset
        if da <= 0:
            out.append(a)
        if da * db < 0:
            out.append(a + da / (da - db) * (b - a))
    return np.array(out)


def exact_voronoi_cell(points, i):
    cell = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    for j, p in enumerate(points):
        if j != i:
            # |q - p_i| <= |q - p_j|  <=>  2 (p_j - p_i) . q <= |p_j|^2 - |p_i|^2
            cell = clip_half_plane(cell, 2 * (p - points[i]), p @ p - points[i] @ points[i])
    return cell


def polygon_area_centroid(polygon):
    x, y = polygon[:, 0], polygon[:, 1]
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y
    area = cross.sum() / 2
    centroid = np.array([((x + np.roll(x, -1)) * cross).sum(), ((y + np.roll(y, -1)) * cross).sum()]) / (6 * area)
    return area, centroid


def constant_basis():
    # one basis function that is 1 everywhere on Q: a huge-sigma Gaussian, renormalised
    sigma = 1e3
    return Basis(centres=np.array([[0.5, 0.5]]), sigma=sigma, rho_trunc=10.0), 2 * np.pi * sigma**2


def test_moments_match_exact_voronoi_polygons_for_a_constant_field():
    rng = np.random.default_rng(0)
    points = rng.uniform(0.05, 0.95, size=(12, 2))
    basis, scale = constant_basis()
    grid = QuadratureGrid.build(basis, 400)
    w_s = 150.0
    moments = basis_moments(grid, points, sensing_weight=w_s)
    mass, centroid = moments.centroids(np.array([scale]))  # phi = 1
    for i in range(len(points)):
        area, exact_centroid = polygon_area_centroid(exact_voronoi_cell(points, i))
        assert mass[i] == pytest.approx(w_s * area, rel=0.02, abs=w_s * 2e-4)
        assert np.linalg.norm(centroid[i] - exact_centroid) < 3e-3
    assert mass.sum() == pytest.approx(w_s, rel=1e-6)  # the cells tile Q (phi = 1 to within 1e-7)


def test_cost_gradient_is_minus_mass_times_centroid_error():
    """dH/dp_i = -M_i (C_i - p_i) - alpha_i (the paper, from [1]); checked by central differences."""
    rng = np.random.default_rng(1)
    basis = Basis(centres=rng.uniform(0.2, 0.8, size=(4, 2)), sigma=0.2, rho_trunc=0.5)
    a = np.array([10.0, 5.0, 0.0, 20.0])
    path = rng.uniform(0.1, 0.9, size=(6, 2))
    grid = QuadratureGrid.build(basis, 300)

    def H(p):
        return cost(basis_moments(grid, p, sensing_weight=150.0), [p], a, neighbour_weight=6.0)

    moments = basis_moments(grid, path, sensing_weight=150.0)
    mass, centroid = moments.centroids(a)
    alpha = 6.0 * (np.roll(path, -1, 0) + np.roll(path, 1, 0) - 2 * path)
    analytic = -mass[:, None] * (centroid - path) - alpha
    h = 2e-3
    for i in range(len(path)):
        for k in range(2):
            plus, minus = path.copy(), path.copy()
            plus[i, k] += h
            minus[i, k] -= h
            numeric = (H(plus) - H(minus)) / (2 * h)
            assert numeric == pytest.approx(analytic[i, k], rel=0.05, abs=0.02 * np.abs(analytic).max())


def test_b_matrices_are_the_moment_of_k_about_each_waypoint():
    rng = np.random.default_rng(2)
    basis = Basis(centres=rng.uniform(0, 1, size=(3, 2)), sigma=0.3, rho_trunc=1.0)
    grid = QuadratureGrid.build(basis, 50)
    points = rng.uniform(0, 1, size=(5, 2))
    moments = basis_moments(grid, points, sensing_weight=2.0)
    # slow plain reference: loop over the grid
    reference = np.zeros((5, 3, 2))
    for q, k in zip(grid.points, grid.basis_values):
        i = np.argmin(np.linalg.norm(points - q, axis=1))
        reference[i] += 2.0 * grid.cell_area * k[:, None] * (q - points[i])[None, :]
    assert np.allclose(moments.b_matrices(), reference, atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_compiled_b_velocities_have_the_bits_of_the_einsum_over_b_matrices(seed):
    # the planner's b-terms (eq. 19) feed the chaotic adaptation: held to the plain formulation to the bit,
    # on moments and velocities of wildly different magnitudes, signed zeros and zero rows included
    rng = np.random.default_rng(seed)
    n_waypoints, n_basis = 60, 7
    moments = BasisMoments(
        waypoints=rng.uniform(0, 1, (n_waypoints, 2)),
        labels=np.zeros(10, dtype=np.int64),
        mass=rng.normal(size=(n_waypoints, n_basis)) * 10.0 ** rng.uniform(-10, 3, (n_waypoints, n_basis)),
        first=rng.normal(size=(n_waypoints, n_basis, 2)) * 10.0 ** rng.uniform(-10, 3, (n_waypoints, n_basis, 2)),
        second_about=np.zeros((n_waypoints, n_basis)),
    )
    moments.mass[::5] = 0.0
    moments.first[::5] = 0.0
    velocity = rng.normal(size=(n_waypoints, 2)) * 10.0 ** rng.uniform(-8, 2, (n_waypoints, 2))
    velocity[::7] = 0.0
    velocity[::11, 0] = -0.0
    want = np.einsum("imk,ik->im", moments.b_matrices(), velocity)
    assert moments.b_velocities(velocity).tobytes() == want.tobytes()


def test_zero_mass_cells_have_no_centroid_error():
    basis = Basis(centres=np.array([[0.1, 0.1]]), sigma=0.05, rho_trunc=0.1)
    grid = QuadratureGrid.build(basis, 100)
    points = np.array([[0.1, 0.1], [0.9, 0.9]])  # the second cell sees none of the field
    mass, centroid = basis_moments(grid, points, sensing_weight=1.0).centroids(np.array([1.0]))
    assert mass[1] == 0.0 and np.array_equal(centroid[1], points[1])


@pytest.mark.parametrize("sizes", [(20,) * 16, (44, 44), (5, 12, 7)])
@pytest.mark.parametrize("n_basis", [1, 25])
def test_fleet_centroids_and_neighbour_cost_have_the_bits_of_one_robot_at_a_time(sizes, n_basis):
    # the planner weighs every robot's cells by its own estimate in one call (BasisMoments.fleet_centroids)
    from mjtestbed.planning.coverage import neighbour_cost

    rng = np.random.default_rng(n_basis + len(sizes))
    basis = Basis(centres=rng.uniform(0.1, 0.9, (n_basis, 2)), sigma=0.2, rho_trunc=0.5)
    points = rng.uniform(0, 1, (sum(sizes), 2))
    moments = basis_moments(QuadratureGrid.build(basis, 40), points, sensing_weight=150.0)
    estimates = 10.0 ** rng.uniform(-3, 2, (len(sizes), n_basis))
    mass, centroid = moments.fleet_centroids(estimates, sizes)
    ends = np.cumsum(sizes)
    paths = []
    for a, start, end in zip(estimates, ends - np.array(sizes), ends):
        m, c = moments.centroids(a, slice(start, end))
        assert np.array_equal(mass[start:end], m) and np.array_equal(centroid[start:end], c)
        paths.append(points[start:end])
    plain = 0.5 * 6.0 * sum(float(np.sum((np.roll(p, -1, axis=0) - p) ** 2)) for p in paths)
    assert neighbour_cost(paths, neighbour_weight=6.0) == plain


@pytest.mark.parametrize("seed", range(4))
def test_compiled_fleet_first_moments_have_the_bits_of_the_einsum(seed):
    from mjtestbed.planning.coverage import _fleet_first_moments

    rng = np.random.default_rng(seed)
    n_rob, n, n_basis = 16, 20, 25
    first = rng.normal(size=(n_rob * n, n_basis, 2)) * 10.0 ** rng.uniform(-8, 3, (n_rob * n, n_basis, 2))
    first[::7] = 0.0
    estimates = np.abs(rng.normal(size=(n_rob, n_basis))) * 10.0 ** rng.uniform(-3, 3, (n_rob, n_basis))
    estimates[3] = 0.0
    want = np.einsum("rimk,rm->rik", first.reshape(n_rob, n, n_basis, 2), estimates).reshape(-1, 2)
    assert _fleet_first_moments(first, estimates, n).tobytes() == want.tobytes()
