"""The informative-path law for the waypoints, eqs. (11)-(16).

u_i = K (M_hat_i e_hat_i + alpha_i) / beta_hat_i with alpha_i = W_n (p_{i+1} + p_{i-1} - 2 p_i) and
beta_hat_i = M_hat_i + 2 W_n; the gate I_i stops a waypoint whose motion would lower the estimated
stability margin (dS/dp_i . u_i < 0), once it has been up for longer than the dwell time.
"""

from __future__ import annotations

import functools
from typing import Sequence

import numpy as np


@functools.lru_cache(maxsize=64)
def closed_neighbours(sizes: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(next, previous) flat indices of every waypoint of closed paths of ``sizes`` waypoints stacked
    one after another: waypoint i of a path is followed by i + 1, the last by the path's first."""
    ends = np.cumsum(sizes)
    index = np.arange(int(ends[-1]))
    first = np.repeat(ends - np.asarray(sizes), sizes)
    last = np.repeat(ends - 1, sizes)
    nxt = np.where(index == last, first, index + 1)
    prv = np.where(index == first, last, index - 1)
    for a in (nxt, prv):
        a.setflags(write=False)
    return nxt, prv


def neighbour_pull(waypoints: np.ndarray, neighbour_weight: float, sizes: Sequence[int] | None = None) -> np.ndarray:
    """alpha_i = W_n (p_{i+1} + p_{i-1} - 2 p_i) on a closed path (n, 2) -> (n, 2), eq. (12); or on
    the closed paths of ``sizes`` waypoints each, stacked (W, 2) (the same numbers, one call for a fleet)."""
    nxt, prv = closed_neighbours((len(waypoints),) if sizes is None else tuple(sizes))
    return neighbour_weight * (waypoints[nxt] + waypoints[prv] - 2 * waypoints)


def waypoint_control(
    waypoints: np.ndarray, mass: np.ndarray, centroid: np.ndarray, *, gain: float, neighbour_weight: float,
    sizes: Sequence[int] | None = None,
) -> np.ndarray:  # fmt: skip
    """Control law (11) for one robot's closed path, or for the robots of ``sizes`` waypoints stacked.

    Args:
      waypoints: (n, 2) the robot's waypoints p_i (or (W, 2), the paths of ``sizes`` stacked).
      mass: (n,) estimated masses M_hat_i of their Voronoi cells.
      centroid: (n, 2) estimated centroids C_hat_i (equal to p_i for zero-mass cells, so e = 0 there).
      gain: K (a scalar multiple of the identity).
      neighbour_weight: W_n.
      sizes: waypoints per robot when several paths are stacked; None: one path.

    Returns:
      u: (n, 2).
    """
    return gain * sensing_and_neighbour_terms(waypoints, mass, centroid, neighbour_weight=neighbour_weight,
                                              sizes=sizes) / (mass + 2 * neighbour_weight)[:, None]


def sensing_and_neighbour_terms(
    waypoints: np.ndarray, mass: np.ndarray, centroid: np.ndarray, *, neighbour_weight: float,
    sizes: Sequence[int] | None = None,
) -> np.ndarray:  # fmt: skip
    """M_hat_i e_hat_i + alpha_i (n, 2) (or stacked (W, 2)): the numerator of law (11), whose norm is
    the waypoint error of Fig. 8."""
    return mass[:, None] * (centroid - waypoints) + neighbour_pull(waypoints, neighbour_weight, sizes)


class WaypointGate:
    """The switching signal I_i of eq. (16) for the waypoints of one robot, with a dwell time.

    I_i = 0 when dS/dp_i . u_i < 0 and the gate has been up for longer than ``dwell``; 1 otherwise.
    ``switched_up`` holds t_u, the last time each gate went from 0 to 1.
    """

    def __init__(self, n_waypoints: int, *, dwell: float, start_time: float = 0.0):
        self.dwell = float(dwell)
        self.open = np.ones(n_waypoints, dtype=bool)
        self.switched_up = np.full(n_waypoints, float(start_time))

    def update(self, time: float, margin_gradient: np.ndarray, control: np.ndarray, *,
               where: np.ndarray | None = None) -> np.ndarray:
        """Decide I_i at ``time`` from dS/dp (n, 2) and u (n, 2); returns I (n,) as floats 0/1.

        ``where`` (n,) bool: decide only these waypoints; the others keep their state (one gate for a
        fleet's stacked waypoints, where a robot whose LP failed has no margin gradient this iteration).
        """
        # Finite by construction: the LP module caps the chord derivative at tangency (Remark III.1).
        harmful = np.einsum("ij,ij->i", margin_gradient, control) < 0
        close = harmful & (time - self.switched_up > self.dwell)
        if where is not None:
            close = np.where(where, close, ~self.open)
        reopened = ~close & ~self.open
        self.switched_up[reopened] = time
        # A gate that is up and harmful but still inside its dwell time stays up (the "otherwise" branch).
        self.open = ~close
        return self.open.astype(float)


def limit_waypoint_steps(
    velocity: np.ndarray, dt: float, max_step: float, sizes: Sequence[int] | None = None
) -> np.ndarray:
    """One robot's p_dot (n, 2) with its gain scaled down so that no waypoint moves more than ``max_step``
    in one iteration (or the robots' of ``sizes`` waypoints, stacked (W, 2), each scaled on its own).

    Why (the paper's footnote 2: the waypoints must never outrun the robots). The planner integrates
    the law with its own step dt (0.01) but the robots fly 1 / outer_hz = T seconds (0.1) per
    iteration, so a waypoint step dp_i = dt p_dot_i lands in T seconds of flight. The follower keeps
    its segment j and fraction f and blends the waypoints linearly over those T seconds
    (PathFollower.set_path), so its reference x = (1 - f) p_j + f p_{j+1} moves at
        dx/dt = s t_j + ((1 - f) dp_j + f dp_{j+1}) / T,     |dx/dt| <= s + max_i |dp_i| / T,
    with s its speed along the path. With max_step = eta v_max T the deformation adds at most
    eta v_max, and the follower flies s <= v_max - max_i |dp_i| / T while it blends, so no reference
    ever moves faster than v_max, whatever the LP speeds (which often sit at v_max themselves).

    The scaling is one time-varying gain per robot, K^r = K min(1, max_step / max_i |dt u_i|) > 0,
    which the paper allows (K_i^r uniformly positive definite, possibly time-varying): each term of
    dV/dt keeps its sign, and the path's flow keeps its direction, only slower. Scaling each waypoint
    on its own (K_i^r per waypoint) was tried: it also bounds the steps, but it bends the flow (a
    waypoint slowed more than its neighbours), and on the paper's scenario the gated paths then kept
    creeping for the whole budget of 1500 iterations (mean waypoint error 0.06-0.15, S = 28-39)
    instead of stopping (error 0, S = +43.5 to +44.8 kinematic). The b-term (19) must use the p_dot returned here.
    """
    sizes = (len(velocity),) if sizes is None else tuple(sizes)
    if not sizes[0]:
        return velocity
    steps = dt * np.linalg.norm(velocity, axis=1)
    largest = np.maximum.reduceat(steps, np.cumsum(sizes) - np.asarray(sizes))  # per robot
    limited = largest > max_step
    scale = np.where(limited, max_step / np.where(limited, largest, 1.0), 1.0)
    return velocity * np.repeat(scale, sizes)[:, None]  # x 1.0 is exact: an unlimited robot's p_dot unchanged
