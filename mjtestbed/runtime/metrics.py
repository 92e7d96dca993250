"""The quantities of the paper's Figs. 4-11, one row per outer-loop iteration (DESIGN.md section 5)."""

from __future__ import annotations

import functools
from typing import Sequence

import numpy as np

from mjtestbed.planning.coverage import cost
from mjtestbed.planning.planner import Planner, PlanStep


def coefficient_error(estimates: np.ndarray, truth: np.ndarray) -> float:
    """Mean over robots of |a_hat_r - a| (Fig. 4); estimates (N, m), truth (m,)."""
    return float(np.mean(np.linalg.norm(estimates - truth, axis=1)))


def consensus_error(estimates: np.ndarray) -> float:
    """Mean over robot pairs of |a_hat_r - a_hat_r'| (Fig. 5); 0 for one robot.

    All N (N - 1) / 2 pairs in one call: np.vecdot of a row with itself is the dot product that
    np.linalg.norm takes of one vector (the same BLAS sum), so each norm has the bits of
    np.linalg.norm(a_hat_i - a_hat_j) (tests/test_metrics.py).
    """
    first, second = _pairs(len(estimates))  # (0, 1), (0, 2), ..., (1, 2), ...: pairs i < j in order
    if not len(first):
        return 0.0
    differences = estimates[first] - estimates[second]
    return float(np.mean(np.sqrt(np.vecdot(differences, differences))))


@functools.lru_cache(maxsize=8)
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """np.triu_indices(n, 1), made once per fleet size (every metrics row asks; read-only)."""
    first, second = np.triu_indices(n, 1)
    first.setflags(write=False)
    second.setflags(write=False)
    return first, second


def integral_parameter_error(estimates: np.ndarray, truth: np.ndarray, information: np.ndarray) -> float:
    """Mean over robots of int_0^t w_r (K_{p_r}(tau)^T a_tilde_r(t))^2 dtau = a_tilde^T Lambda_r a_tilde (Fig. 6)."""
    errors = estimates - truth
    return float(np.mean(np.einsum("ri,rij,rj->r", errors, information, errors)))


class MetricsTracker:
    """Computes every metric of an iteration from the planner's step and the true field.

    Args:
      truth: (m,) the true parameters a (known to the testbed, not to the robots).
      poi: (k, 2) the true points of interest; phi: (k,) their true growth rates.
    """

    def __init__(self, planner: Planner, truth: np.ndarray, poi: np.ndarray, phi: np.ndarray):
        self.planner = planner
        self.truth = np.asarray(truth, dtype=float)
        self.poi, self.phi = np.asarray(poi, dtype=float), np.asarray(phi, dtype=float)
        self._true_lp = planner.new_speed_lp()  # the same LP as the robots', on the true phi
        # while the paths are shaped, the planner solves the true LP in the same build as the robots'
        self._monitor_slot = planner.add_monitored_field(self.truth)
        self._gain_inverse = 1.0 / np.asarray(planner.estimator.gains.adaptation_gain, dtype=float)
        self.true_profile = None  # the true LP's whole answer at the latest row

    def set_truth(self, truth: np.ndarray, phi: np.ndarray) -> None:
        """The true field changed (field events): new a (m,) and phi (k,) on the same points; the
        planner's monitored true LP follows."""
        self.truth = np.asarray(truth, dtype=float).copy()
        self.phi = np.asarray(phi, dtype=float).copy()
        self.planner.set_monitored_field(self._monitor_slot, self.truth)

    @property
    def true_periods(self) -> np.ndarray | None:
        """The path periods T_r (s) of the true speed LP at the latest row (None before the first)."""
        return None if self.true_profile is None else self.true_profile.periods

    def true_margin(self, paths: Sequence[np.ndarray]) -> float:
        """The stability margin S under the true phi for the given paths; the LP's whole answer is
        kept in ``true_profile`` (the loop reads the path periods from it)."""
        self.true_profile = self._true_lp.solve(list(paths), self.poi, self.phi, gradients=False)
        return float(self.true_profile.margin)

    def _true_margin_of(self, step: PlanStep, paths: Sequence[np.ndarray]) -> float:
        if step.monitored:
            self.true_profile = step.monitored[self._monitor_slot]
            return float(self.true_profile.margin)
        return self.true_margin(paths)

    def row(self, step: PlanStep, *, accumulation: np.ndarray, tracking_error: float) -> dict[str, float]:
        """The metrics of one iteration, keyed by METRIC_NAMES."""
        planner = self.planner
        paths = [step.moments.waypoints[cells] for cells in planner.robot_slices()]
        errors = step.estimates - self.truth
        lyapunov = cost(step.moments, paths, self.truth, neighbour_weight=planner.settings.neighbour_weight)
        lyapunov += 0.5 * float(np.sum(errors * errors * self._gain_inverse))
        estimated = step.profiles[0]
        if estimated is None:
            estimated = planner.solve_speeds(0, gradients=False)
        return {
            "coef_error": coefficient_error(step.estimates, self.truth),
            "consensus_error": consensus_error(step.estimates),
            "integral_param_error": integral_parameter_error(step.estimates, self.truth, planner.estimator.information),
            "lyapunov": lyapunov,
            "mean_waypoint_error": float(np.mean(step.waypoint_errors)),
            "stability_margin": self._true_margin_of(step, paths),
            "stability_margin_est": float("nan") if estimated is None else float(estimated.margin),
            "mean_accumulation": float(np.mean(accumulation)),
            "max_accumulation": float(np.max(accumulation)),
            "tracking_error": float(tracking_error),
        }
