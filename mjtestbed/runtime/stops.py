"""How a run ends, and the small named checks that end a broken one (RotorPy simulate.py's pattern:
an exit-status enum and one predicate per reason to stop).

A run that keeps flying is not necessarily a run that means something: robots blown kilometres away
by an absurd wind, a margin that became NaN, an NMPC run that its SE(3) fallback flew throughout. Each
such state is one predicate here, returning a one-line reason (or None); the loop calls them at every
iteration boundary (``Run._progress``) and a reason becomes a HealthFault, so the run ends ``failed``
with the reason as summary.json's ``error`` and exit status 1. The thresholds are the scenario's
``[health]`` section (scenario.HealthSection, documented defaults there).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping

import numpy as np

__all__ = [
    "EXIT_CODES",
    "Status",
    "fallback_flew",
    "fallback_share",
    "fallback_warning",
    "far_from_reference",
    "non_finite_metric",
    "reference_bound",
]


class Status(str, enum.Enum):
    """How a run ended, with a human message."""

    COMPLETED = "completed"
    INTERRUPTED = "interrupted"
    FAILED = "failed"

    @property
    def message(self) -> str:
        return {
            Status.COMPLETED: "the run finished its learning, shaping and settling phases",
            Status.INTERRUPTED: "the run was interrupted; the files hold everything up to the interruption",
            Status.FAILED: "the run stopped on an error; see summary.json 'error'",
        }[self]


# exit status of `mjtestbed run` per status (DESIGN.md section 7); an interrupted run exits 128 + its
# signal's number (130 SIGINT, 143 SIGTERM, 129 SIGHUP)
EXIT_CODES = {Status.COMPLETED: 0, Status.FAILED: 1}

# Metrics whose NaN is a value, not a fault: undefined until their phase (z_peak_growth, flown_margin_settled:
# settling; stability_margin_est: before the first speed LP on the estimate), or without an estimator.
MAY_BE_UNDEFINED = frozenset({"stability_margin_est", "z_peak_growth", "flown_margin_settled", "estimation_error"})
# Margins are +inf when there is no point of interest to cover (speed_lp NO_POINTS_OF_INTEREST).
MAY_BE_INFINITE = frozenset({"stability_margin", "stability_margin_est", "flown_margin",
                             "flown_margin_planning_radius", "flown_margin_settled"})


def reference_bound(scale: float, altitude: float, configured: float = 0.0) -> float:
    """The distance (m) from its reference beyond which a robot is lost: ``configured`` if > 0, else
    the arena's diagonal (sqrt(2 scale^2 + altitude^2)): further than the whole arena is not tracking."""
    return configured if configured > 0 else math.sqrt(2.0 * scale**2 + altitude**2)


def far_from_reference(positions: np.ndarray, references: np.ndarray, bound: float) -> str | None:
    """A robot further than ``bound`` metres from its reference (or at a non-finite position)."""
    distances = np.linalg.norm(np.asarray(positions, float) - np.asarray(references, float), axis=1)
    bad = np.flatnonzero(~(distances <= bound))  # NaN counts as too far
    if bad.size == 0:
        return None
    r = int(bad[0])
    return (f"robot_{r} is {distances[r]:.4g} m from its reference, beyond the bound of {bound:.4g} m "
            "(health.max_reference_distance)")


def non_finite_metric(metrics: Mapping[str, float]) -> str | None:
    """A metric that is NaN where it is defined, or infinite where only a margin may be."""
    for name, value in metrics.items():
        value = float(value)
        if math.isnan(value) and name not in MAY_BE_UNDEFINED:
            return f"metric {name} is NaN"
        if math.isinf(value) and name not in MAY_BE_INFINITE:
            return f"metric {name} is {value}"
    return None


def fallback_share(report: Mapping[str, Mapping]) -> dict[str, tuple[float, int]]:
    """Per robot of a fleet report: (share of its controller updates not flown on a fresh solve,
    updates). The fallbacks are the previous plan and the SE(3) controller (controllers/base.py)."""
    shares = {}
    for robot, stats in report.items():
        if not isinstance(stats, Mapping) or not stats.get("updates"):
            continue
        fallbacks = stats.get("fallback_plan", 0) + stats.get("fallback_se3", 0)
        shares[robot] = (fallbacks / stats["updates"], int(stats["updates"]))
    return shares


def fallback_flew(report: Mapping[str, Mapping], limit: float, *, min_updates: int) -> str | None:
    """A controller whose fallback flew more than ``limit`` of its updates, once it has made
    ``min_updates`` (a few failed solves in the first second are not yet a share of a run)."""
    for robot, (share, updates) in fallback_share(report).items():
        if updates >= min_updates and share > limit:
            return (f"{robot}'s controller fell back on {share:.0%} of its {updates} updates, more than "
                    f"health.fallback_fail_share = {limit:.0%}")
    return None


def fallback_warning(report: Mapping[str, Mapping], limit: float) -> str | None:
    """A warning for a controller whose fallback flew more than ``limit`` of its updates (run's end)."""
    over = [f"{robot} {share:.1%}" for robot, (share, _) in fallback_share(report).items() if share > limit]
    if not over:
        return None
    return f"controller fallback flew more than health.fallback_warn_share = {limit:.0%} of the updates: {', '.join(over)}"


def failed_solves(report: Mapping[str, Mapping]) -> str | None:
    """A warning naming every controller with failed solves: each failure was survived (a fallback flew),
    but a run whose solver fails is not the run that was asked for, so it is said, not only counted."""
    failing = [f"{robot} {stats['failures']} of {stats.get('solves', 0)}" for robot, stats in report.items()
               if isinstance(stats, Mapping) and stats.get("failures")]
    return f"controller solves failed: {', '.join(failing)}" if failing else None


def separation_warning(report: Mapping, distance: float) -> str | None:
    """A warning when two robots came closer than ``distance`` (scenario separation.distance, where two
    hulls can touch) with the separation filter off, or when the filter's guarantee did not hold
    throughout (run's end): it keeps the true centres `distance_m` apart only while every robot stays
    within `tracking_allowance_m` of its reference, so a robot that flew further off is said, with the
    closest approach the run measured."""
    closest = report.get("closest_approach_m")  # with the filter on, distance is its own (summary.json distance_m)
    too_close = closest is not None and closest < distance
    came = (f"separation: robots {report['closest_pair']} came {closest:.3f} m apart at t = "
            f"{report['closest_approach_time']:.2f} s" if too_close else "")
    if not report.get("enabled"):
        return (f"{came} with the separation filter off, closer than separation.distance = {distance} m, where two "
                f"hulls can touch (separation.enabled = true keeps them apart)" if too_close else None)
    error, allowance = report.get("max_tracking_error_m") or 0.0, report["tracking_allowance_m"]
    if too_close:
        return (f"{came}, closer than separation.distance = {distance} m "
                f"(the largest tracking error {error:.3f} m, allowance {allowance} m)")
    if error > allowance:
        approach = "one robot: no pair" if closest is None else f"closest approach {closest:.3f} m"
        covering = math.ceil(round(error * 100.0, 9)) / 100.0  # in whole cm: the allowance that would have held
        return (f"separation: robot {report['max_tracking_error_robot']} flew {error:.3f} m off its reference at "
                f"t = {report['max_tracking_error_time']:.2f} s, beyond separation.tracking_allowance = {allowance} m: "
                f"the {distance} m guarantee did not hold then ({approach}; an allowance of {covering:.2f} m would "
                f"cover this flight)")
    return None
