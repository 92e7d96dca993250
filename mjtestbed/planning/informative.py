"""The informative-path law for the waypoints, eqs. (11)-(16).

u_i = K (M_hat_i e_hat_i + alpha_i) / beta_hat_i with alpha_i = W_n (p_{i+1} + p_{i-1} - 2 p_i) and
beta_hat_i = M_hat_i + 2 W_n; the gate I_i stops a waypoint whose motion would lower the estimated
stability margin (dS/dp_i . u_i < 0), once it has been up for longer than the dwell time.
"""

from __future__ import annotations

import numpy as np


def neighbour_pull(waypoints: np.ndarray, neighbour_weight: float) -> np.ndarray:
    """alpha_i = W_n (p_{i+1} + p_{i-1} - 2 p_i) on a closed path (n, 2) -> (n, 2), eq. (12)."""
    return neighbour_weight * (np.roll(waypoints, -1, axis=0) + np.roll(waypoints, 1, axis=0) - 2 * waypoints)


def waypoint_control(
    waypoints: np.ndarray, mass: np.ndarray, centroid: np.ndarray, *, gain: float, neighbour_weight: float
) -> np.ndarray:
    """Control law (11) for one robot's closed path.

    Args:
      waypoints: (n, 2) the robot's waypoints p_i.
      mass: (n,) estimated masses M_hat_i of their Voronoi cells.
      centroid: (n, 2) estimated centroids C_hat_i (equal to p_i for zero-mass cells, so e = 0 there).
      gain: K (a scalar multiple of the identity).
      neighbour_weight: W_n.

    Returns:
      u: (n, 2).
    """
    error = centroid - waypoints
    beta = mass + 2 * neighbour_weight
    return gain * (mass[:, None] * error + neighbour_pull(waypoints, neighbour_weight)) / beta[:, None]


class WaypointGate:
    """The switching signal I_i of eq. (16) for the waypoints of one robot, with a dwell time.

    I_i = 0 when dS/dp_i . u_i < 0 and the gate has been up for longer than ``dwell``; 1 otherwise.
    ``switched_up`` holds t_u, the last time each gate went from 0 to 1.
    """

    def __init__(self, n_waypoints: int, *, dwell: float, start_time: float = 0.0):
        self.dwell = float(dwell)
        self.open = np.ones(n_waypoints, dtype=bool)
        self.switched_up = np.full(n_waypoints, float(start_time))

    def update(self, time: float, margin_gradient: np.ndarray, control: np.ndarray) -> np.ndarray:
        """Decide I_i at ``time`` from dS/dp (n, 2) and u (n, 2); returns I (n,) as floats 0/1."""
        # Finite by construction: the LP module caps the chord derivative at tangency (Remark III.1).
        harmful = np.einsum("ij,ij->i", margin_gradient, control) < 0
        close = harmful & (time - self.switched_up > self.dwell)
        reopened = ~close & ~self.open
        self.switched_up[reopened] = time
        # A gate that is up and harmful but still inside its dwell time stays up (the "otherwise" branch).
        self.open = ~close
        return self.open.astype(float)
