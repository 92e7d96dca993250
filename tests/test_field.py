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
