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

import math
from dataclasses import dataclass

import numpy as np

from mjtestbed.scenario import FORGETTING  # the one list of the scenario's adaptation.forgetting choices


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

        basis_values: (N, m) K(p_r); phi_values: (N,) the measured phi(p_r); weight: w_r (0 switches it
        off), one for all robots or one per robot (N,).
        """
        if np.ndim(weight) == 0:
            if weight == 0.0:
                return
            self.information += weight * dt * np.einsum("ri,rj->rij", basis_values, basis_values)
            self.measurements += weight * dt * basis_values * phi_values[:, None]
            return
        scale = np.asarray(weight, dtype=float) * dt  # (N,)
        if not np.any(scale):
            return
        self.information += scale[:, None, None] * np.einsum("ri,rj->rij", basis_values, basis_values)
        self.measurements += scale[:, None] * basis_values * phi_values[:, None]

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


# -- life-long: noticing a change and learning again (issue "life-long") --------------------------------


def detection_threshold(floor: float, noise: float, samples: int, false_alarm: float) -> float:
    """The threshold on the windowed mean of |residual| that sensor noise alone crosses with
    probability at most ``false_alarm`` per window.

    Why this value. With an exact estimate the residual r = phi_measured - K^T a_hat is the sensor's
    noise e ~ N(0, sigma^2), sigma = sensor.measurement_noise. E|e| = sigma sqrt(2 / pi), and the
    window mean m = (1/n) sum |e_i| is a (sigma / sqrt(n))-Lipschitz function of n standard normals,
    so by Gaussian concentration (Tsirelson-Ibragimov-Sudakov) P(m - E m > t) <= exp(-n t^2 / (2 sigma^2)).
    Setting that to ``false_alarm`` gives t = sigma sqrt(2 ln(1 / false_alarm) / n). The estimate is
    never exact: after learning, |K^T a_tilde| along the paths is small but not zero (and the b-term
    moves a_hat while the paths shape), so ``floor`` (phi units) is added for that model error. With
    false_alarm = 1e-12 a run of 10^6 windows trips on noise with probability <= 1e-6 (union bound);
    a vanished hot spot of strength 60 leaves a residual of tens of phi units under the path, far above.
    """
    return float(floor + noise * (math.sqrt(2.0 / math.pi) + math.sqrt(2.0 * math.log(1.0 / false_alarm) / samples)))


@dataclass(frozen=True)
class RelearningSettings:
    """How the robots notice a change of the field and learn it again, after the learning phase.

    Attributes:
      forgetting: what a detection does to Lambda_r, lambda_r besides turning w_r back on:
        "none" keeps them (the old data outweigh the new by their integration time), "exponential"
        fades them with time constant ``forgetting_time`` while w_r is on, "reset" zeroes them.
      forgetting_time: tau (s) of the exponential forgetting.
      relearn_time: s that w_r stays on after a detection; 0 never turns it on (the paper: detection
        is then only reported, and nothing can change).
      window: s of measurements the residual statistic averages.
      floor: phi units of residual the learned estimate may leave (detection_threshold).
      noise: the sensor's measurement noise std (sensor.measurement_noise).
      false_alarm: probability per window that noise alone trips the detector.
    """

    forgetting: str = "none"
    forgetting_time: float = 5.0
    relearn_time: float = 30.0
    window: float = 1.0
    floor: float = 5.0
    noise: float = 0.0
    false_alarm: float = 1e-12


class Relearning:
    """Change detection from the measurement residual, and the re-learning it starts.

    Fed every measurement after the learning phase (Planner.observe). Each robot keeps the mean of
    |phi_measured(p_r) - K(p_r)^T a_hat_r| over its last ``window`` seconds; when any robot's mean
    exceeds the threshold (detection_threshold) it raises an alarm to the team (one bit over the
    network the consensus term already uses). Why the team: a robot that did not see the change still
    holds its old Lambda_r, lambda_r, whose pull gamma (Lambda_r a_hat_r - lambda_r) towards the old a
    would fight the consensus spreading the new one. On the alarm every robot applies the forgetting
    and turns its measurement weight w_r back on for ``relearn_time`` seconds; the statistic restarts
    once the re-learning ends (with the new estimate). Without an alarm nothing here touches the
    estimator, so a run whose field never changes is the paper's run exactly.
    """

    def __init__(self, settings: RelearningSettings, n_robots: int, weight: float):
        if settings.forgetting not in FORGETTING:
            raise ValueError(f"adaptation.forgetting must be one of {FORGETTING}, got {settings.forgetting!r}")
        self.settings = settings
        self.weight = float(weight)
        self.time = 0.0  # flight time since the learning phase ended
        self.until = np.full(n_robots, -math.inf)  # re-learning runs while time < until
        self.hold_until = -math.inf  # no new alarm before this
        self.detections: list[tuple[float, tuple[int, ...], float]] = []  # (flight time, robots, statistic)
        self.threshold = math.nan
        self._buffer: np.ndarray | None = None
        self._kept: np.ndarray | None = None  # 1 where the buffer's sample counts (with ``usable`` samples), else all do
        self._count = 0
        self._n_robots = n_robots
        self.statistic = np.zeros(n_robots)

    def relearning(self) -> np.ndarray:
        """(N,) bool: robots whose measurement weight is on now."""
        return self.time < self.until

    def _restart_window(self) -> None:
        self._count = 0

    def observe(self, estimator: ParameterEstimator, basis_values: np.ndarray, phi_values: np.ndarray,
                dt: float, flight_time: float, *, usable: np.ndarray | None = None) -> None:
        """One control period's measurements: learnt from by the robots re-learning, else watched for a
        change. ``usable`` (N,) False leaves a robot's sample out of both (Planner._basis_values): a
        believed position at a truncation circle gives a residual of up to a jump of K (53 phi units
        under a hot spot of 60), which outdoors tripped the detector with no change of the field
        before such samples were left out. The window mean is then over the samples kept (the
        threshold's bound, for n samples, loosens with fewer: outdoors the 30 mm band holds 44-47% of
        the paper run's samples, seeds 0..3, in the lab 1%)."""
        s = self.settings
        self.time = float(flight_time)
        if self._buffer is None:
            samples = max(1, int(round(s.window / dt)))
            self._buffer = np.zeros((samples, self._n_robots))
            self.threshold = detection_threshold(s.floor, s.noise, samples, s.false_alarm)
        active = self.relearning()
        if active.any():
            weights = np.where(active if usable is None else active & usable, self.weight, 0.0)
            if s.forgetting == "exponential":
                decay = math.exp(-dt / s.forgetting_time)
                estimator.information[active] *= decay
                estimator.measurements[active] *= decay
            estimator.observe(basis_values, phi_values, dt, weight=weights)
            self._restart_window()
            return
        residual = np.abs(phi_values - np.einsum("rm,rm->r", basis_values, estimator.estimates))
        samples = len(self._buffer)
        slot = self._count % samples
        if usable is not None:  # a sample left out adds 0 to the window's sum and nothing to its count
            residual = np.where(usable, residual, 0.0)
            if self._kept is None:
                self._kept = np.ones(self._buffer.shape)
            self._kept[slot] = usable
        self._buffer[slot] = residual
        self._count += 1
        if self._count < samples or self.time < self.hold_until:
            return
        # the window mean as np.mean computes it (the sum over the window, then / count), per control period
        total = np.add.reduce(self._buffer, axis=0)
        counted = samples if self._kept is None else np.maximum(np.add.reduce(self._kept, axis=0), 1.0)
        self.statistic = total / counted
        tripped = self.statistic > self.threshold
        if not tripped.any():
            return
        self.detections.append((self.time, tuple(int(r) for r in np.flatnonzero(tripped)), float(self.statistic.max())))
        self._restart_window()
        if s.relearn_time <= 0:  # report only (the paper's law cannot re-learn); do not re-report every window
            self.hold_until = self.time + 10 * s.window
            return
        if s.forgetting == "reset":
            estimator.information[:] = 0.0
            estimator.measurements[:] = 0.0
        self.until[:] = self.time + s.relearn_time
