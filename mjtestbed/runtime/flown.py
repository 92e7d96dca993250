"""What the robots actually flew, measured against the persistent-sensing task (DESIGN.md section 5).

The speed LP's margin S is a promise made on the planned paths and speeds: S = min_q c sum_r
tau_r(q) / T_r - phi(q), with tau_r(q) / T_r the fraction of robot r's period its footprint covers q.
The *flown* margin keeps the promise's form but takes the fractions from the true trajectory: the share
of robot r's last T_r seconds of flight in which q lay inside its footprint. In settling, the *settled*
flown margin takes them over the last whole laps instead (``settled_windows``). Physics robots lag their
reference, and while the paths deform the references slow down (paths.PathFollower), so the flown
margin is what Z actually sees; with the kinematic robots of a settled run it equals the LP margin up
to the sampling of the window.

``PeakGrowth`` is the settling check that Z stays bounded: how much higher Z's peak rose over the
last period than over the period before.
"""

from __future__ import annotations

import functools
import math

import numpy as np

INITIAL_CAPACITY = 4096  # samples of history kept per robot to start with (82 s at 50 Hz); it grows
# The running counts' type. Only differences of counts W samples apart are read, and int32 arithmetic wraps
# modulo 2^32, so the difference is exact for any length of run while a window holds < 2^31 samples (~1.4
# years at 50 Hz); int32 halves the ring against int64 (105 -> 52 MB at swarm16's 16 robots, 100 points,
# 2 radii) and the memory every sample writes
COUNT_DTYPE = np.int32


# flown_margin_settled looks back over at most this many periods of the slowest robot: two laps of it, and
# of the faster robots as many whole laps as fit; within the ring FlownMargin keeps anyway (its first
# 4096 samples hold 2 x 2 periods of up to 41 s at 50 Hz), where the whole of a long settling would grow it
SETTLED_SPAN = 2


def settled_windows(periods, elapsed: float) -> np.ndarray:
    """(N,) each robot's window for flown_margin_settled, seconds: the most whole periods T_r that fit in
    the settling flown so far, ``elapsed`` seconds, capped at SETTLED_SPAN slowest periods; at least one.

    One window of T_r (flown_margin) is a snapshot: where robots hold each other (the separation filter)
    or gusts delay them, no two laps are alike, and the last one decides. Z stays bounded when the
    coverage over many laps beats the growth, so the settled margin averages whole laps (a whole number of
    them: in a periodic flight it is the one-lap margin again, up to the sampling of the windows).
    """
    periods = np.asarray(periods, dtype=float)
    span = min(float(elapsed), SETTLED_SPAN * float(np.max(periods)))
    return np.maximum(1.0, np.floor(span / periods + 1e-9)) * periods


def _holding(capacity: int, window: int) -> int:
    """The ring's size to hold twice ``window`` samples: ``capacity`` doubled until it is above 2 window."""
    while capacity <= 2 * window:
        capacity *= 2
    return capacity


def window_samples(period: float, sample_dt: float) -> int:
    """The number of samples in a window of ``period`` seconds: round(period / sample_dt); 0 if not finite.

    One definition for the tracker and for any check that recomputes it: the window is a whole number
    of samples, so the fractions are exact counts and a recomputation agrees to the last bit.
    """
    if not (math.isfinite(period) and period > 0):
        return 0
    return int(round(period / sample_dt))


class FlownMargin:
    """The flown margin of every footprint radius, fed the true planar positions at the control rate.

    Per robot and radius it keeps a ring buffer of running sums: the number of samples so far in which
    each point of interest lay inside the footprint. The count over the last W samples is then one
    subtraction, so a sample costs O(N m) and a query O(N m), whatever the window.

    Args:
      poi: (m, 2) the true points of interest, environment units; phi: (m,) their true growth rates.
      consumption_rate: c.
      radii: (R,) footprint radii, environment units (e.g. the consuming radius and the planning rho).
      n_robots: N.
      sample_dt: seconds between samples (the control period).
      longest_window: samples the longest window asked for will span, when known before sampling (a
        replay): the ring is made to hold it from the start, else the history a window needs is
        overwritten before the first query grows the ring.
    """

    def __init__(self, poi: np.ndarray, phi: np.ndarray, *, consumption_rate: float, radii, n_robots: int,
                 sample_dt: float, longest_window: int = 0):
        self.poi = np.asarray(poi, dtype=float)
        self.phi = np.asarray(phi, dtype=float)
        self._poi_x, self._poi_y = self.poi[:, 0].copy(), self.poi[:, 1].copy()  # contiguous, for sample()
        self.consumption_rate = float(consumption_rate)
        self._squared_radii = np.asarray(radii, dtype=float) ** 2  # (R,)
        self.sample_dt = float(sample_dt)
        self.n_robots = int(n_robots)
        self.samples = 0  # samples taken so far
        self._kept_from = 0  # the oldest sample count whose sums are kept (raised when the ring grows)
        # sums[k % capacity] = covered-sample counts (R, N, m) after k samples; sums[0] = 0
        capacity = _holding(INITIAL_CAPACITY, longest_window)
        self._sums = np.zeros((capacity, len(self._squared_radii), self.n_robots, len(self.poi)), dtype=COUNT_DTYPE)

    @property
    def capacity(self) -> int:
        return len(self._sums)

    def sample(self, positions: np.ndarray) -> None:
        """One sample: the robots' true planar positions (N, 2), held over the next sample_dt. The counts
        after it are those before plus, per radius, robot and point, whether dx^2 + dy^2 <= radius^2: one
        compiled pass, every control period (tests/test_flown.py holds it to the numpy formulation)."""
        previous = self._sums[self.samples % self.capacity]
        self.samples += 1
        _compiled_count()(np.ascontiguousarray(positions, dtype=float), self._poi_x, self._poi_y, self._squared_radii,
                          previous, self._sums[self.samples % self.capacity])

    def _reserve(self, window: int) -> None:
        """Keep at least twice the longest window asked for. History already overwritten stays lost:
        a window longer than what is kept is cut to what is kept (see ``fractions``)."""
        if window < self.capacity // 2:
            return
        capacity = _holding(self.capacity, window)
        grown = np.zeros((capacity,) + self._sums.shape[1:], dtype=COUNT_DTYPE)
        kept = min(self.samples, self.capacity - 1)
        for k in range(self.samples - kept, self.samples + 1):
            grown[k % capacity] = self._sums[k % self.capacity]
        self._sums = grown
        self._kept_from = max(self._kept_from, self.samples - kept)

    def fractions(self, periods: np.ndarray) -> np.ndarray:
        """(R, N, m) the fraction of robot r's last window of periods[r] seconds in which each point
        lay inside its footprint of each radius; NaN for a robot whose period is not finite and positive.

        The window of robot r is its last W_r = window_samples(T_r) samples; before W_r samples have
        been taken (or kept), it is all the samples there are.
        """
        periods = np.asarray(periods, dtype=float)
        out = np.full(self._sums.shape[1:], np.nan)
        windows = [window_samples(float(t), self.sample_dt) for t in periods]
        self._reserve(max(windows, default=0))
        oldest = max(self.samples - self.capacity + 1, self._kept_from)
        now = self._sums[self.samples % self.capacity]
        for r, window in enumerate(windows):
            start = max(self.samples - window, oldest)
            if window == 0 or start >= self.samples:
                continue
            counts = now[:, r] - self._sums[start % self.capacity][:, r]
            out[:, r] = counts / (self.samples - start)
        return out

    def margins(self, periods: np.ndarray) -> np.ndarray:
        """(R,) min over the points of interest (phi > 0 now: a field that changes in flight leaves
        points of no interest among ``poi``) of c sum_r fraction_r(q) - phi(q), one per radius."""
        fractions = self.fractions(periods)
        interest = self.phi > 0
        if not interest.any() or np.isnan(fractions).any():
            return np.full(len(self._squared_radii), np.nan)
        return np.min((self.consumption_rate * fractions.sum(axis=1) - self.phi)[:, interest], axis=1)


def _count_kernel(positions, poi_x, poi_y, squared_radii, previous, out):  # pragma: no cover (compiled)
    """out[k, r, q] = previous[k, r, q] + (robot r's footprint of radius k covers point q): the squared
    distance dx * dx + dy * dy against the squared radius, as FlownMargin's numpy formulation takes it."""
    for r in range(len(positions)):
        for q in range(len(poi_x)):
            dx, dy = positions[r, 0] - poi_x[q], positions[r, 1] - poi_y[q]
            distance2 = dx * dx + dy * dy
            for k in range(len(squared_radii)):
                out[k, r, q] = previous[k, r, q] + (1 if distance2 <= squared_radii[k] else 0)


@functools.cache
def _compiled_count():
    """`_count_kernel` compiled by numba on first use (cached on disk), not at import."""
    import numba

    return numba.njit(cache=True)(_count_kernel)


class PeakGrowth:
    """The growth of Z's per-period peak: (max Z over the last P seconds) - (max Z over the P before).

    Fed max_q Z(q) after every control step (kept whole: 8 bytes a sample). Bounded Z in its periodic steady state has the same peak
    in every period, so the growth is ~0 there; a Z that grows without bound shows a positive growth
    of about (phi - c * coverage) * P per period. NaN until 2P seconds of samples exist.
    """

    def __init__(self, sample_dt: float):
        self.sample_dt = float(sample_dt)
        self._peaks = np.zeros(INITIAL_CAPACITY)
        self.samples = 0

    def sample(self, peak: float) -> None:
        if self.samples == len(self._peaks):
            self._peaks = np.concatenate([self._peaks, np.zeros(len(self._peaks))])
        self._peaks[self.samples] = peak
        self.samples += 1

    def growth(self, period: float) -> float:
        window = window_samples(period, self.sample_dt)
        if window == 0 or self.samples < 2 * window:
            return float("nan")
        last = self._peaks[self.samples - window : self.samples]
        before = self._peaks[self.samples - 2 * window : self.samples - window]
        return float(last.max() - before.max())
