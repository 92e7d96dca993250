"""The adaptation law for the parameter estimates a_hat_r, eqs. (17)-(23).

Lambda_r and lambda_r integrate the robot's point measurements while its weight w_r is on (eqs. 17, 18).
The estimate moves by

    d a_hat_r / dt = Gamma ( -b_r - gamma (Lambda_r a_hat_r - lambda_r) - zeta sum_r' l_rr' (a_hat_r - a_hat_r') )

projected so that a_hat_r >= 0 (eqs. 20-23). With gamma = 3000 the gamma Lambda term is stiff: an
explicit Euler step diverges once dt gamma eig(Lambda) > 2. We step the linear part by backward Euler,
split in two (Lie splitting): first each robot's own measurement term, an (m x m) solve per robot,
then the consensus coupling, an (N x N) solve shared by all parameters. Each half is unconditionally
stable and contracts towards the true a when the measurements are exact, so the split keeps that
property at a fraction of the cost of one dense (N m) solve. The b-term stays explicit; the projection
is then the clip to a_hat >= 0, the Euclidean projection onto the feasible set, which never moves an
estimate away from the true a >= 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AdaptationGains:
    """Gains of eqs. (17)-(23).

    Attributes:
      gamma: the gain on the measurement term (3000 in the paper).
      adaptation_gain: the diagonal of Gamma, shape (m,) or a scalar (identity in the paper).
      consensus: zeta * l_rr', the consensus strength; the paper takes D_max large so it is constant.
      learning_weight: w_r while the learning phase is on.
      max_distance: D_max of eq. (21); None means every pair communicates with ``consensus``.
    """

    gamma: float = 3000.0
    adaptation_gain: float | np.ndarray = 1.0
    consensus: float = 20.0
    learning_weight: float = 3.0
    max_distance: float | None = None


def consensus_weights(positions: np.ndarray, gains: AdaptationGains) -> np.ndarray:
    """zeta l_rr' for robot positions (N, 2): an (N, N) symmetric matrix with a zero diagonal (eq. 21)."""
    n = len(positions)
    if gains.max_distance is None:
        weights = np.full((n, n), gains.consensus)
    else:
        distance = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
        # zeta scales the strength D_max - |p_r - p_r'|, normalised so that touching robots get `consensus`.
        weights = gains.consensus * np.clip(gains.max_distance - distance, 0, None) / gains.max_distance
    np.fill_diagonal(weights, 0.0)
    return weights


class ParameterEstimator:
    """Every robot's a_hat_r, Lambda_r and lambda_r, initialised to zero as in the paper."""

    def __init__(self, n_robots: int, n_params: int, gains: AdaptationGains):
        self.gains = gains
        self.estimates = np.zeros((n_robots, n_params))
        self.information = np.zeros((n_robots, n_params, n_params))  # Lambda_r
        self.measurements = np.zeros((n_robots, n_params))  # lambda_r
        self._gain_diag = np.broadcast_to(np.asarray(gains.adaptation_gain, dtype=float), (n_params,)).copy()

    @property
    def n_robots(self) -> int:
        return self.estimates.shape[0]

    @property
    def n_params(self) -> int:
        return self.estimates.shape[1]

    def observe(self, basis_values: np.ndarray, phi_values: np.ndarray, dt: float, *, weight: float) -> None:
        """Integrate eqs. (17)-(18) over dt for measurements at the robots' positions.

        basis_values: (N, m) K(p_r); phi_values: (N,) the measured phi(p_r); weight: w_r (0 switches it off).
        """
        if weight == 0.0:
            return
        self.information += weight * dt * np.einsum("ri,rj->rij", basis_values, basis_values)
        self.measurements += weight * dt * basis_values * phi_values[:, None]

    def step(self, dt: float, *, b_terms: np.ndarray, positions: np.ndarray) -> None:
        """Advance every a_hat_r by dt (backward Euler on the linear part, then projection).

        b_terms: (N, m) the b_r of eq. (19); positions: (N, 2) robot positions for eq. (21).
        """
        n, m = self.estimates.shape
        gain = self._gain_diag
        # 1. each robot's measurement term: (I + dt Gamma gamma Lambda_r) a = a_hat + dt Gamma (gamma lambda_r - b_r)
        systems = np.eye(m) + dt * self.gains.gamma * gain[None, :, None] * self.information
        rhs = self.estimates + dt * gain * (self.gains.gamma * self.measurements - b_terms)
        estimates = np.linalg.solve(systems, rhs[:, :, None])[:, :, 0]
        # 2. consensus: (I_N + dt Gamma_j L) a_j = a_j for every parameter j (one N x N system each)
        coupling = consensus_weights(positions, self.gains)
        if n > 1 and np.any(coupling):
            laplacian = np.diag(coupling.sum(axis=1)) - coupling
            systems = np.eye(n) + dt * gain[:, None, None] * laplacian  # (m, N, N)
            estimates = np.linalg.solve(systems, estimates.T[:, :, None])[:, :, 0].T
        self.estimates = np.maximum(estimates, 0.0)

    def errors(self, truth: np.ndarray) -> np.ndarray:
        """a_tilde_r = a_hat_r - a for every robot: (N, m)."""
        return self.estimates - truth
