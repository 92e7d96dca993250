import numpy as np
import pytest

from mjtestbed.planning.field import (
    PAPER_ACTIVE,
    PAPER_VALUE,
    Basis,
    SensoryField,
    grid_centres,
    paper_basis,
    parameters_from_active,
)


def test_basis_value_at_centre_and_truncation():
    basis = paper_basis()
    k = basis(basis.centres[12])
    assert k[12] == pytest.approx(1.0 / (2 * np.pi * 0.4**2))
    # just inside and just outside the truncation radius of centre 13 (0.5, 0.5)
    inside = basis(np.array([0.5 + 0.1999, 0.5]))[12]
    outside = basis(np.array([0.5 + 0.2001, 0.5]))[12]
    assert inside == pytest.approx(np.exp(-(0.1999**2) / (2 * 0.16)) / (2 * np.pi * 0.16))
    assert outside == 0.0


def test_near_truncation_is_within_the_band_of_some_truncation_circle():
    """Against a plain loop over points and centres, on points placed at known distances from the
    circle of centre 13 (0.5, 0.5) and at random."""
    basis = paper_basis()
    band = 1e-3
    offsets = np.array([-2.0, -0.999, -0.5, 0.0, 0.5, 0.999, 2.0]) * band  # from the circle, radially
    ray = np.array([np.cos(np.radians(45)), np.sin(np.radians(45))])  # where no other circle comes within 0.04
    on_ray = basis.centres[12] + (basis.rho_trunc + offsets)[:, None] * ray
    points = np.concatenate([on_ray, np.random.default_rng(3).uniform(0, 1, (400, 2))])
    expected = [any(abs(np.hypot(*(q - mu)) - basis.rho_trunc) < band for mu in basis.centres) for q in points]
    got = basis.near_truncation(points, band)
    assert got.tolist() == expected
    # the ray's points: near exactly where |offset| < band
    assert got[:7].tolist() == [False, True, True, True, True, True, False]
    assert 0 < np.count_nonzero(expected) < len(expected) - 7  # the random points test both outcomes
    assert not basis.near_truncation(points, 0.0).any()
    assert basis.near_truncation(points.reshape(-1, 1, 2), band).shape == (len(points), 1)


def test_centres_are_numbered_row_by_row_from_one():
    centres = paper_basis().centres
    assert np.allclose(centres[0], [0.1, 0.1])  # j = 1
    assert np.allclose(centres[4], [0.9, 0.1])  # j = 5
    assert np.allclose(centres[5], [0.1, 0.3])  # j = 6
    assert np.allclose(centres[24], [0.9, 0.9])  # j = 25


def test_paper_field_has_the_right_shape_of_interest():
    basis = paper_basis()
    field = SensoryField(basis, parameters_from_active(basis.size, PAPER_ACTIVE, PAPER_VALUE))
    grid = grid_centres(10)
    phi = field(grid)
    interest = phi > 0
    assert interest.sum() == 52  # DESIGN.md section 8: 52 points of interest
    # the left half, well away from the active centres, is static
    assert np.all(phi[grid[:, 0] < 0.3] == 0)
    # the active centres are dynamic, the inactive centre 13 (0.5, 0.5) is not
    assert field(np.array([0.9, 0.5])) > 50 and field(np.array([0.5, 0.5])) == 0


def test_bad_parameters_are_refused():
    basis = paper_basis()
    with pytest.raises(ValueError, match="outside 1..25"):
        parameters_from_active(25, [26], 1.0)
    with pytest.raises(ValueError, match=">= 0"):
        SensoryField(basis, -np.ones(25))
    with pytest.raises(ValueError, match="sigma"):
        Basis(centres=np.zeros((1, 2)), sigma=0.0, rho_trunc=0.2)
