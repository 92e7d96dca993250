"""One outer-loop step of the persistent informative controller for all robots (pure numpy + HiGHS).

Per iteration: the Voronoi moments of every waypoint (one partition over all robots), each robot's
control law (11) with its own estimate, its estimated speed LP with the margin gradient (10), the gate
(16), the waypoint update (15), and the adaptation step (20)-(23) with the b-term (19) of the same
cells. Measurements between iterations are fed in by ``observe`` at the controller rate.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from mjtestbed.planning.adaptation import AdaptationGains, ParameterEstimator, Relearning, RelearningSettings
from mjtestbed.planning.coverage import BasisMoments, QuadratureGrid, basis_moments
from mjtestbed.planning.field import Basis
from mjtestbed.planning.informative import (
    WaypointGate,
    limit_waypoint_steps,
    sensing_and_neighbour_terms,
    waypoint_control,
)
from mjtestbed.planning.speed_lp import SpeedLP, SpeedProfile

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlannerSettings:
    """The gains of the waypoint law and of the speed LP (paper units).

    No defaults here: every value comes from the scenario (mjtestbed/scenario.py holds the one
    default of each, with the paper's values), through `runtime.loop.planner_settings`.
    """

    gain: float  # K
    neighbour_weight: float  # W_n
    sensing_weight: float  # W_s
    dt: float  # planner time per iteration
    dwell: float  # tau_dwell
    quadrature: int  # quadrature grid resolution of the Voronoi integrals
    rho: float  # planning footprint radius
    consumption_rate: float  # c
    v_min: float
    v_max: float
    poi_threshold: float  # a grid point is of interest to robot r where phi_hat_r exceeds this
    # the most a waypoint moves in one iteration (environment units; inf = unlimited): eta * v_max /
    # outer_hz, so that the waypoints never outrun the robots (limit_waypoint_steps)
    max_step: float


@dataclass(frozen=True)
class PlanStep:
    """What one planner iteration saw and did. Arrays are per robot: tuples of length N."""

    moments: BasisMoments  # of the waypoints before the update
    estimates: np.ndarray  # (N, m) a_hat before the update
    gates: tuple  # (n_r,) I_i^r
    gradient_norms: tuple  # (n_r,) |M_hat e_hat + alpha|
    profiles: tuple  # SpeedProfile of each robot's estimate, or None in the learning phase
    lp_failures: int  # LPs that did not solve this iteration (their previous profile was reused)
    # SpeedProfile of each monitored field (Planner.add_monitored_field) over the same paths, without margin
    # gradients; empty in the learning phase
    monitored: tuple = ()

    @property
    def waypoint_errors(self) -> np.ndarray:
        """I_i^r |M_hat e_hat + alpha| for every waypoint, stacked (W,) (Fig. 8)."""
        return np.concatenate([g * n for g, n in zip(self.gates, self.gradient_norms)])


class Planner:
    """The paths, estimates and gates of all robots, advanced one outer-loop iteration at a time.

    Args:
      settings: gains.
      basis: the basis functions K (known to the robots).
      initial_paths: N arrays (n_r, 2) of waypoints in Q.
      poi_candidates: (k, 2) the grid whose points become points of interest where phi_hat > threshold.
      adaptation: gains of the adaptation law.
      relearning: change detection and forgetting after the learning phase (None: the paper's law
        alone, w_r = 0 for good).
    """

    def __init__(
        self,
        settings: PlannerSettings,
        basis: Basis,
        initial_paths: Sequence[np.ndarray],
        poi_candidates: np.ndarray,
        *,
        adaptation: AdaptationGains,
        relearning: RelearningSettings | None = None,
        truncation_band: float = 0.0,
    ):
        self.settings = settings
        self.basis = basis
        # measurements whose believed position lies within this of a truncation circle are not learnt
        # from (_basis_values says why); environment units, 0 = every measurement (exact positions, the paper)
        self.truncation_band = float(truncation_band)
        self.ambiguous_samples = 0  # robot-samples left out for it (learning and change detection), over the run
        self.paths = [np.array(p, dtype=float) for p in initial_paths]
        self.poi_candidates = np.asarray(poi_candidates, dtype=float)
        self._poi_basis = basis(self.poi_candidates)
        self.grid = QuadratureGrid.build(basis, settings.quadrature)
        self.estimator = ParameterEstimator(len(self.paths), basis.size, adaptation)
        self.relearning = (None if relearning is None
                           else Relearning(relearning, len(self.paths), adaptation.learning_weight))
        self.gate = WaypointGate(sum(len(p) for p in self.paths), dwell=settings.dwell)  # all waypoints, stacked
        # One LP for all robots' estimates (the chord lengths and the matrix depend only on the
        # paths, so they are built once per iteration) and one for margins asked for outside step.
        self._lp = self.new_speed_lp()
        self._monitor_lp = self.new_speed_lp()
        self._monitored = np.zeros((0, len(self.poi_candidates)))  # (K, k) phi of fields to monitor
        self._profiles: list[SpeedProfile | None] = [None] * len(self.paths)
        self._moments = None  # the latest step's Voronoi moments (gated paths often stand still)
        self.time = 0.0
        self.iteration = 0

    def new_speed_lp(self) -> SpeedLP:
        """A speed LP with the planner's footprint, consumption rate and speed bounds."""
        s = self.settings
        return SpeedLP(rho=s.rho, consumption_rate=s.consumption_rate, v_min=s.v_min, v_max=s.v_max)

    @property
    def n_robots(self) -> int:
        return len(self.paths)

    def robot_slices(self) -> list[slice]:
        """Where each robot's waypoints sit in the stacked (W, ...) arrays."""
        ends = np.cumsum([len(p) for p in self.paths])
        return [slice(int(end - len(p)), int(end)) for end, p in zip(ends, self.paths)]

    def observe(self, positions: np.ndarray, phi_measured: np.ndarray, dt: float, *, learning: bool,
                time: float = 0.0) -> None:
        """Feed the measurements phi(p_r) taken at positions (N, 2) over dt seconds of flight, ending at
        flight time ``time`` (s)."""
        if not learning and self.relearning is None:
            return
        basis_values, usable = self._basis_values(positions)
        if learning:  # the measurement term (17)-(18) is off after the learning phase (w_r = 0) ...
            weight = self.estimator.gains.learning_weight
            self.estimator.observe(basis_values, phi_measured, dt,
                                   weight=weight if usable is None else np.where(usable, weight, 0.0))
        else:  # ... unless a detected change turns it back on (the detector watches the samples learning would use)
            self.relearning.observe(self.estimator, basis_values, np.asarray(phi_measured, dtype=float), dt, time,
                                    usable=usable)

    def _basis_values(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """K at the believed positions (N, m), and (N,) which robots' measurements may be learnt from;
        None: all (no truncation band).

        Why. phi is measured where a robot is, K is evaluated where it believes it is (DESIGN.md
        section 4). K jumps at every truncation circle (Basis.near_truncation), so a sample whose
        believed position is within the positioning error of one can pair phi from one side with K from
        the other: a regressor wrong by ~0.88 a_j in one sample, which the stiff law (gamma = 3000) then
        holds. Measured on swarm16, lab profile (0.29 mm RMS estimate error per axis): 4-12 such
        samples in the learning lap, depending on the seed, left integral_param_error at 0.29-11 at its
        end (8e-5 to 3e-3 of its peak); with exact positions 0.35, and with these samples left out
        (a 1 mm band) 0.37-1.43 over the same seeds. Leaving a sample out loses little: a robot crosses
        the band in a fraction of one control period (about 1% of the samples in the lab; outdoors, GNSS with
        a 14 mm drift, the 30 mm band holds about a third, and the learning still gains: 19-25% -> 4.4-9.5%
        coefficient error, README "Measurements").
        """
        if self.truncation_band <= 0.0:
            return self.basis(positions), None
        values, near = self.basis.values_near_truncation(positions, self.truncation_band)
        self.ambiguous_samples += int(np.count_nonzero(near))
        return values, ~near

    def phi_of_interest(self, a: np.ndarray) -> np.ndarray:
        """phi = K^T a on the candidate grid (k,), zeroed where it does not exceed the threshold.

        The speed LP leaves points with phi <= 0 unconstrained, so every candidate can always be
        passed: the LP keeps its size and HiGHS its warm start as points become of interest.
        """
        return self._phis_of_interest(np.asarray(a)[None])[0]

    def _phis_of_interest(self, estimates: np.ndarray) -> np.ndarray:
        """phi_of_interest of each row of ``estimates`` (K, m): (K, k). One matrix-vector product per
        estimate (as phi_of_interest alone: a matrix product of all of them would round otherwise),
        the threshold in one call."""
        phi = np.array([self._poi_basis @ a for a in estimates])
        return np.where(phi > self.settings.poi_threshold, phi, 0.0)

    def solve_speeds(self, robot: int, *, gradients: bool = True) -> SpeedProfile | None:
        """Robot ``robot``'s speed LP on its own estimate (None while it knows no point of interest).

        For monitoring (e.g. the estimated margin while the learning phase holds the paths): it has
        its own LP, so it leaves the warm starts of the robots' LPs in `step` alone.
        """
        phi = self.phi_of_interest(self.estimator.estimates[robot])
        if not np.any(phi > 0):
            return None
        return self._monitor_lp.solve(self.paths, self.poi_candidates, phi, gradients=gradients)

    def add_monitored_field(self, a: np.ndarray) -> int:
        """Also solve the speed LP of the field K^T a (m,) at every shaping step, over the same paths
        and candidate points, in the same build as the robots' LPs; its profile (no gradients) comes
        back in PlanStep.monitored[index]. For the testbed's view of the truth: the robots never see it.

        Points where K^T a <= 0 are left out (free rows), so the field's points of interest are the
        candidates with phi > 0.
        """
        phi = np.maximum(self._poi_basis @ np.asarray(a, dtype=float), 0.0)
        self._monitored = np.vstack([self._monitored, phi])
        return len(self._monitored) - 1

    def set_monitored_field(self, index: int, a: np.ndarray) -> None:
        """Replace monitored field ``index``'s parameters (the truth of a field that changes in flight)."""
        self._monitored[index] = np.maximum(self._poi_basis @ np.asarray(a, dtype=float), 0.0)

    def _solve_all_speeds(self, estimates: np.ndarray) -> tuple[list[SpeedProfile | None], tuple]:
        """Every robot's speed LP on its own estimate (N, m), and every monitored field's, in one build:
        (robot profiles, None where a robot knows no point of interest; monitored profiles).

        Each is the whole-fleet LP under that field (robot r plans everyone's speeds under its own
        belief). After consensus the estimates nearly agree, and the optimal basis of one field's
        simplex run is then optimal for the others too: SpeedLP.solve_fields answers those from it
        (one FTRAN each), so the step's LP cost is one simplex run plus O(N) per robot, not N runs
        of an LP of size O(N)."""
        phis = np.vstack([self._phis_of_interest(estimates), self._monitored])
        gradients = np.arange(len(phis)) < self.n_robots  # field r warm-starts from robot r's basis
        profiles = self._lp.solve_fields(self.paths, self.poi_candidates, phis, gradients=gradients)
        n = self.n_robots
        robots = [p if known else None for p, known in zip(profiles[:n], (phis[:n] > 0).any(axis=1).tolist())]
        return robots, tuple(profiles[n:])

    def step(self, robot_positions: np.ndarray, *, shaping: bool) -> PlanStep:
        """One iteration. robot_positions (N, 2) in environment units (for the consensus weights).

        The waypoint law, the gate and the step limit run on all robots' waypoints stacked (W, 2), one
        numpy call for the fleet; each robot's cells are weighed by its own estimate
        (BasisMoments.fleet_centroids) and its step limited on its own (limit_waypoint_steps).
        """
        s = self.settings
        sizes = tuple(len(p) for p in self.paths)
        slices = self.robot_slices()
        stacked = np.concatenate(self.paths)
        moments = self._moments
        if moments is None or not np.array_equal(moments.waypoints, stacked):  # else: paths held still, same cells
            moments = self._moments = basis_moments(self.grid, stacked, sensing_weight=s.sensing_weight)
        estimates = self.estimator.estimates.copy()
        lp_failures = 0
        profiles, monitored = self._solve_all_speeds(estimates) if shaping else ([None] * self.n_robots, ())
        mass, centroid = moments.fleet_centroids(estimates, sizes)
        u = waypoint_control(stacked, mass, centroid, gain=s.gain, neighbour_weight=s.neighbour_weight, sizes=sizes)
        norms = np.linalg.norm(sensing_and_neighbour_terms(stacked, mass, centroid, neighbour_weight=s.neighbour_weight,
                                                           sizes=sizes), axis=1)
        if shaping:
            solved = [profile is not None and profile.ok for profile in profiles]
            for r, profile in enumerate(profiles):
                if solved[r]:
                    self._profiles[r] = profile
                else:
                    lp_failures += 1
                    log.warning("speed LP of robot %d failed at iteration %d: %s", r, self.iteration,
                                "no point of interest" if profile is None else profile.status)
            # robot r's gate from its own LP's dS/dp_r; without a margin gradient, do not risk moving the path
            gradient = np.concatenate([profile.margin_gradients[r] if ok else np.zeros((n, 2))
                                       for r, (profile, ok, n) in enumerate(zip(profiles, solved, sizes))])
            where = None if all(solved) else np.repeat(solved, sizes)
            gate = self.gate.update(self.time, gradient, u, where=where)
            if where is not None:
                gate = gate * where
            velocity = limit_waypoint_steps(gate[:, None] * u, s.dt, s.max_step, sizes)  # (W, 2) p_dot
        else:
            gate = np.ones(len(stacked))  # I = 1, but the learning phase holds the waypoints still
            velocity = np.zeros_like(u)
        b_per_waypoint = moments.b_velocities(velocity)
        if len(set(sizes)) == 1:  # each robot's rows summed in order, as b_per_waypoint[cells].sum(axis=0)
            b_terms = b_per_waypoint.reshape(self.n_robots, sizes[0], -1).sum(axis=1)
        else:
            b_terms = np.stack([b_per_waypoint[cells].sum(axis=0) for cells in slices])
        self.estimator.step(s.dt, b_terms=b_terms, positions=np.asarray(robot_positions, dtype=float))
        moved = np.clip(stacked + s.dt * velocity, 0.0, 1.0)  # waypoints stay in Q
        self.paths = [moved[cells] for cells in slices]
        self.time += s.dt
        self.iteration += 1
        return PlanStep(
            moments=moments,
            estimates=estimates,
            gates=tuple(gate[cells] for cells in slices),
            gradient_norms=tuple(norms[cells] for cells in slices),
            profiles=tuple(self._profiles) if shaping else (None,) * self.n_robots,
            lp_failures=lp_failures,
            monitored=monitored,
        )

    def current_speeds(self, robot: int) -> np.ndarray | None:
        """The speeds (n_r,) of robot's latest successful LP, or None before the first."""
        profile = self._profiles[robot]
        return None if profile is None else profile.speeds(robot)
