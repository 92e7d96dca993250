"""Persistent-sensing speed LP (Smith, Schwager, Rus 2012), as DESIGN.md section 3 states it.

N robots fly closed polylines in environment units; on robot r's segment j (waypoint j -> j+1, the
last wrapping to 0) the inverse speed alpha_rj [s per unit length] is constant. With the period
T_r = sum_j alpha_rj L_rj and the per-cycle coverage time tau_r(q) = sum_j alpha_rj l_rj(q) (l_rj(q):
length of segment j inside the footprint disc of radius rho around q), the stability margin is

    S = min over points of interest q (phi(q) > 0) of  sum_r c_r tau_r(q) / T_r - phi(q).

Maximising S over the speeds is linear-fractional; Charnes-Cooper (y = alpha / T_r, t_r = 1 / T_r)
turns it into the LP

    maximise s   s.t.  sum_r c_r sum_j l_rj(q) y_rj - s >= phi(q)     for each point of interest q
                       sum_j L_rj y_rj = 1                             for each robot r
                       t_r / v_max <= y_rj <= t_r / v_min,  t_r >= 0,  s free.

(solved in u = y - t/v_max >= 0, which turns the lower speed bound into a column bound). A point of
interest that no path passes within rho of has the row -s >= phi(q), so it pins S at -phi(q) by
itself. Points with phi <= 0 are kept as free rows: the caller may pass all candidate points.

dS/dp for every waypoint comes from the same solve (envelope theorem): the LP's coefficients depend
on the waypoints only through l_rj(q) and L_rj, so dS/dp = sum_k lambda_k (d A_k / dp) . x* with the
optimal primal x* and the row duals lambda. HiGHS (1.16, sense maximise) reports each row dual as
d(objective)/d(row bound): lambda_q = dS/dphi(q) <= 0 on an active coverage row, and the period
row's dual is dS/d(rhs). So the Lagrangian is S = s - sum_k lambda_k (A_k x - b_k) and
dS/dA_kj = -lambda_k x_j (checked against finite differences in tests/test_speed_lp.py).
Where S is not differentiable (a chord at a kink, a degenerate optimal basis, an optimum about to
switch basis: paper Remark III.1) this is the derivative of the current optimal basis, a one-sided
value; SpeedProfile.degenerate flags degenerate bases, and the chord derivative is capped near
tangency (DEFAULT_HALF_CHORD_FLOOR) so the gradient stays finite.

Several fields over the same paths (each robot's estimate and the truth: SpeedLP.solve_fields) share
the matrix and the cost and differ only in the coverage rows' bounds phi. The duals of a basis do not
depend on the bounds, so an optimal basis B of one field is optimal for another field exactly when it
stays primal feasible there: its vertex is then x' = x + B^-1 (b' - b), with b' - b nonzero only on
the coverage rows B holds at their bound (RHS ranging). After consensus the robots' estimates nearly
agree, and one simplex solve serves every field whose vertex stays feasible: one FTRAN each instead
of a whole-fleet simplex run each, which is what keeps the planner's step linear in N.

Pure numpy + HiGHS, and numba kernels (compiled at their first call, cached in __pycache__) where
numpy's many small temporaries and calls cost more than the arithmetic: the chord lengths and their
derivatives, the coverage sums, a basis's layout and its vertex for another field, the speeds, the
degeneracy test and dS/dp. Each does the numpy formulation's operations in its order, without
fast-math (tests/test_speed_lp_compiled.py holds them to it, bit for bit). No MuJoCo, no casadi.
"""

from __future__ import annotations

import enum
import functools
import math
import warnings
from dataclasses import dataclass
from typing import Sequence

import highspy
import numba
import numpy as np

from mjtestbed.checks import finite_array, positive

__all__ = [
    "DEFAULT_HALF_CHORD_FLOOR",
    "SpeedLP",
    "SpeedLPStatus",
    "SpeedProfile",
    "chord_length_gradients",
    "chord_lengths",
    "solve_speed_lp",
]

# The chord length 2 sqrt(rho^2 - h^2) has an unbounded derivative as the segment becomes tangent to
# the disc (h -> rho). In the derivative only, the half chord w is floored at this fraction of rho:
# |dl/dp| is then at most ~2/DEFAULT_HALF_CHORD_FLOOR (= 200) per unit of waypoint displacement,
# and the cap is active only within ~rho * floor^2 / 2 (= 0.6e-5 for rho = 0.12) of tangency.
DEFAULT_HALF_CHORD_FLOOR = 1e-2


# --------------------------------------------------------------------------------------------------
# Chord lengths
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _ChordGeometry:
    """Geometry of segments a->b against discs (q, rho), per point (m) and segment (S): the chord
    lengths for every pair (the rest of what the chord derivatives need is recomputed for the pairs
    they are asked at: _chord_gradients)."""

    starts: np.ndarray  # (S, 2) a
    points: np.ndarray  # (m, 2) q
    rho: float
    length: np.ndarray  # (S,) |b - a|
    direction: np.ndarray  # (S, 2) unit vector e along the segment (0 for a zero-length segment)
    chord: np.ndarray  # (m, S) l, length of the segment inside the disc
    covered: tuple[np.ndarray, np.ndarray]  # (point, segment) of the pairs with l > 0, by point then segment


def _chord_geometry(starts: np.ndarray, ends: np.ndarray, points: np.ndarray, rho: float) -> _ChordGeometry:
    d = ends - starts
    length = np.hypot(d[:, 0], d[:, 1])
    e = d / np.where(length > 0.0, length, 1.0)[:, None]
    points = np.ascontiguousarray(points, dtype=float)
    starts = np.ascontiguousarray(starts, dtype=float)
    chord, point, seg = _chord_kernel(points, starts, np.ascontiguousarray(ends, dtype=float), e, length, float(rho))
    return _ChordGeometry(starts=starts, points=points, rho=float(rho), length=length, direction=e, chord=chord,
                          covered=(point, seg))


@numba.njit(cache=True)
def _chord_kernel(points, starts, ends, e, length, rho):
    """(m, S) length of segment s inside the disc of radius rho around point q, and its nonzero
    pairs (point, segment) by point then segment (np.nonzero's order).

    Arc-length form of DESIGN.md's u1,2 = (-B -/+ sqrt(D)) / 2A: the line meets the circle at
    s0 -/+ w (sqrt(D) = 2 |d| w), so l = max(0, min(s0 + w, |d|) - max(s0 - w, 0)); D <= 0 <=> w^2 <= 0,
    with s0 = q.e - a.e and h = q.nu - a.nu (nu = e turned +90 deg). The same operations in the
    same order as the numpy formulation, no fast-math: the same bits (tests/test_speed_lp.py holds
    it to that formulation). A disc meets a few percent of the segments: only the points in the
    cells of a grid over them that a segment's bounding box, grown by ``reach``, touches are
    computed; the others are farther than reach from the segment, and reach exceeds rho by a
    margin (1e-6 of the coordinates' scale) far above the rounding of s0, h and even of
    w = sqrt(rho^2 - h^2) at tangency (~sqrt(ulp(rho^2))), so each of them computes to l = 0."""
    m, n_seg = points.shape[0], starts.shape[0]
    chord = np.zeros((m, n_seg))
    rho2 = rho * rho
    x0, x1, y0, y1 = np.inf, -np.inf, np.inf, -np.inf
    for q in range(m):
        x0, x1 = min(x0, points[q, 0]), max(x1, points[q, 0])
        y0, y1 = min(y0, points[q, 1]), max(y1, points[q, 1])
    scale = max(abs(x0), abs(x1), abs(y0), abs(y1))
    for s in range(n_seg):
        scale = max(scale, abs(starts[s, 0]), abs(starts[s, 1]), abs(ends[s, 0]), abs(ends[s, 1]))
    reach = rho + 1e-6 * (rho + scale)
    # the points in a size x size grid of cells over their bounding box (CSR, ascending within a cell)
    size = max(1, int(math.sqrt(m)))
    cell_w = (x1 - x0) / size if x1 > x0 else 1.0
    cell_h = (y1 - y0) / size if y1 > y0 else 1.0
    cell = np.empty(m, dtype=np.int64)
    cell_start = np.zeros(size * size + 1, dtype=np.int64)
    for q in range(m):
        cx = min(int((points[q, 0] - x0) / cell_w), size - 1)
        cy = min(int((points[q, 1] - y0) / cell_h), size - 1)
        cell[q] = cy * size + cx
        cell_start[cell[q] + 1] += 1
    for c in range(size * size):
        cell_start[c + 1] += cell_start[c]
    fill = cell_start[:-1].copy()
    members = np.empty(m, dtype=np.int64)
    for q in range(m):
        members[fill[cell[q]]] = q
        fill[cell[q]] += 1
    per_point = np.zeros(m + 1, dtype=np.int64)
    found = np.empty(max(16, 2 * n_seg), dtype=np.int64)  # q S + s of the nonzero pairs, as found
    n_found = 0
    for s in range(n_seg):
        n = length[s]
        if not n > 0.0:
            continue  # a zero-length segment covers nothing
        e0, e1 = e[s, 0], e[s, 1]
        a_along = starts[s, 0] * e0 + starts[s, 1] * e1  # a.e
        a_offset = starts[s, 1] * e0 - starts[s, 0] * e1  # a.nu
        bx0 = min(starts[s, 0], ends[s, 0]) - reach
        bx1 = max(starts[s, 0], ends[s, 0]) + reach
        by0 = min(starts[s, 1], ends[s, 1]) - reach
        by1 = max(starts[s, 1], ends[s, 1]) + reach
        if bx1 < x0 or bx0 > x1 or by1 < y0 or by0 > y1:
            continue
        cx0 = min(max(int((bx0 - x0) / cell_w), 0), size - 1)
        cx1 = min(max(int((bx1 - x0) / cell_w), 0), size - 1)
        cy0 = min(max(int((by0 - y0) / cell_h), 0), size - 1)
        cy1 = min(max(int((by1 - y0) / cell_h), 0), size - 1)
        for cy in range(cy0, cy1 + 1):
            for cx in range(cx0, cx1 + 1):
                c = cy * size + cx
                for k in range(cell_start[c], cell_start[c + 1]):
                    q = members[k]
                    qx, qy = points[q, 0], points[q, 1]
                    h = (qy * e0 - qx * e1) - a_offset
                    w2 = rho2 - h * h
                    if w2 > 0.0:
                        s0 = (qx * e0 + qy * e1) - a_along
                        w = math.sqrt(w2)
                        piece = min(s0 + w, n) - max(s0 - w, 0.0)
                        if piece > 0.0:
                            chord[q, s] = piece
                            per_point[q + 1] += 1
                            if n_found == found.shape[0]:
                                grown = np.empty(2 * n_found, dtype=np.int64)
                                grown[:n_found] = found
                                found = grown
                            found[n_found] = q * n_seg + s
                            n_found += 1
    # the nonzero pairs by point, then segment (each point's segments ascend: s is the outer loop)
    for q in range(m):
        per_point[q + 1] += per_point[q]
    point = np.empty(per_point[m], dtype=np.int64)
    seg = np.empty(per_point[m], dtype=np.int64)
    at = per_point[:-1].copy()
    for i in range(n_found):
        q, s = found[i] // n_seg, found[i] % n_seg
        point[at[q]], seg[at[q]] = q, s
        at[q] += 1
    return chord, point, seg


def _check_segments(starts, ends, points, rho) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    starts = finite_array("starts", starts, (None, 2))
    ends = finite_array("ends", ends, (starts.shape[0], 2))
    points = finite_array("points", points, (None, 2))
    return starts, ends, points, positive("rho", rho)


def chord_lengths(starts: np.ndarray, ends: np.ndarray, points: np.ndarray, rho: float) -> np.ndarray:
    """Length of each segment inside each disc of radius ``rho``.

    Args:
        starts: (S, 2) segment start points.
        ends: (S, 2) segment end points.
        points: (m, 2) disc centres.
        rho: disc radius, > 0.

    Returns:
        (m, S) array; 0 where the segment misses the disc or only touches it (tangent).
    """
    return _chord_geometry(*_check_segments(starts, ends, points, rho)).chord


def _chord_gradients(geo: _ChordGeometry, point: np.ndarray, seg: np.ndarray, rho: float, half_chord_floor: float):
    """(d l/d start, d l/d end), each (P, 2), for the (point, segment) pairs given by index arrays (P,)."""
    return _chord_gradient_kernel(geo.points, geo.starts, geo.direction, geo.length, geo.chord,
                                  point, seg, float(rho), float(half_chord_floor * rho))


@numba.njit(cache=True)
def _chord_gradient_kernel(points, starts, e, length, chord, point, seg, rho, floor_half):
    """d l/d start and d l/d end of the pairs (point[i], seg[i]), one pass (numpy wrote ~30 (P,)
    temporaries per basis: ~0.1 ms of each speed-LP solve of the swarm).

    l = E n + (1 - E)(s0 + w) - (1 - I)(s0 - w), E: the covered piece ends at b, I: it begins at a,
    n = |b - a|, s0 = (q - a) . e the arc length from a to the foot of q, h = e x (q - a) the signed
    distance of q from the line, w = sqrt(rho^2 - h^2) the half chord. With e along and
    nu = (-e_y, e_x) across the segment: dn/db = e = -dn/da, ds0/db = (h/n) nu,
    ds0/da = -e - (h/n) nu, dw/db = h s0/(n w) nu, dw/da = h (1 - s0/n)/w nu, which gives
    dl/da = -I e + c_a nu and dl/db = E e + c_b nu with the scalars below; w is floored at
    ``floor_half`` (the tangent cap). s0, h and w by the operations of _chord_kernel; no fast-math
    (tests/test_speed_lp.py holds it to the numpy formulation, bit for bit)."""
    n_pairs = point.shape[0]
    d_start = np.empty((n_pairs, 2))
    d_end = np.empty((n_pairs, 2))
    rho2 = rho * rho
    for i in range(n_pairs):
        q, s = point[i], seg[i]
        e0, e1 = e[s, 0], e[s, 1]
        qx, qy = points[q, 0], points[q, 1]
        ax, ay = starts[s, 0], starts[s, 1]
        length_s = length[s]
        s0 = (qx * e0 + qy * e1) - (ax * e0 + ay * e1)
        h = (qy * e0 - qx * e1) - (ay * e0 - ax * e1)
        w2 = rho2 - h * h
        half = math.sqrt(w2) if w2 > 0.0 and length_s > 0.0 else 0.0
        covered = chord[q, s] > 0.0
        big_e = 1.0 if covered and s0 + half >= length_s else 0.0
        big_i = 1.0 if covered and s0 - half <= 0.0 else 0.0
        k_s0 = big_i - big_e
        k_w = 2.0 - big_e - big_i if covered else 0.0
        n = length_s if length_s > 0.0 else 1.0
        w = half if half >= floor_half else floor_half
        c_a = h * (k_w * (1.0 - s0 / n) / w - k_s0 / n)
        c_b = h * (k_w * s0 / (n * w) + k_s0 / n)
        d_start[i, 0] = -big_i * e0 + c_a * -e1
        d_start[i, 1] = -big_i * e1 + c_a * e0
        d_end[i, 0] = big_e * e0 + c_b * -e1
        d_end[i, 1] = big_e * e1 + c_b * e0
    return d_start, d_end


def chord_length_gradients(
    starts: np.ndarray,
    ends: np.ndarray,
    points: np.ndarray,
    rho: float,
    *,
    half_chord_floor: float = DEFAULT_HALF_CHORD_FLOOR,
) -> tuple[np.ndarray, np.ndarray]:
    """Derivatives of :func:`chord_lengths` with respect to the segment's end points.

    Args:
        starts: (S, 2) segment start points.
        ends: (S, 2) segment end points.
        points: (m, 2) disc centres.
        rho: disc radius, > 0.
        half_chord_floor: near tangency the derivative grows like 1/w (w the half chord); w is
            floored at ``half_chord_floor * rho`` in the derivative so it stays finite.

    Returns:
        (d l / d start, d l / d end), each (m, S, 2). Where l is not differentiable the one-sided
        value of the current case is returned: 0 where the segment misses or is exactly tangent,
        the "endpoint inside" branch where an endpoint lies exactly on the circle.
    """
    starts, ends, points, rho = _check_segments(starts, ends, points, rho)
    floor = positive("half_chord_floor", half_chord_floor)
    geo = _chord_geometry(starts, ends, points, rho)
    point, seg = geo.covered  # elsewhere l = 0 on an open set (or tangent): 0
    d_start = np.zeros(geo.chord.shape + (2,))
    d_end = np.zeros_like(d_start)
    d_start[point, seg], d_end[point, seg] = _chord_gradients(geo, point, seg, rho, floor)
    return d_start, d_end


class _CoverageSums:
    """tau_r(q) = sum_j alpha_rj l_rj(q) for K speed profiles at once, in O(nnz) of the chords, with
    the bits of the dense ``np.add.reduceat(chord * alpha, offsets, axis=1)``.

    Why the care: path shaping with gated waypoints is chaotic, so tau must round as the dense sum
    always did. numpy reduces robot r's block x_0..x_{n-1} (n = n_r, x_j = l_rj(q) alpha_rj) as
    x_0 + P(x_1..x_{L}), L = n - 1, P its pairwise sum: for L < 8 a running sum from 0; for
    8 <= L <= 128 eight running sums r_k over the terms i = k mod 8 of the first L - L mod 8,
    combined as ((r_0 + r_1) + (r_2 + r_3)) + ((r_4 + r_5) + (r_6 + r_7)), then the last L mod 8
    terms added one by one (tests/test_speed_lp.py holds this to the dense sum). Adding a zero is
    exact (every term is >= 0), so the same tree over the nonzero chords alone (a disc of radius
    rho meets a few segments, ~2% of the (m, S) pairs) gives the same bits. Blocks of more than 129
    segments (where P splits recursively) take the dense sum.
    """

    def __init__(self, chord: np.ndarray, offsets: np.ndarray, sizes: Sequence[int], covered=None):
        """``covered``: np.nonzero(chord), if known (_ChordGeometry.covered)."""
        m = chord.shape[0]
        n_rob = len(sizes)
        sizes = np.asarray(sizes)
        self.shape = (m, n_rob)
        self._offsets = offsets
        point, seg = np.nonzero(chord) if covered is None else covered  # by point, then segment: in block order
        self.point, self.seg, self.chord = point, seg, chord[point, seg]  # the nonzero chords
        self._dense = chord if sizes.max() > 129 else None
        if self._dense is not None:
            return
        self._key, self._lane, self._blocks = _block_layout(point, seg, np.asarray(offsets, dtype=np.int64))

    def times(self, alpha: np.ndarray) -> np.ndarray:
        """(K, m, N) tau^T for inverse speeds alpha (K, S): tau of profile k is ``times(alpha)[k].T``."""
        if self._dense is not None:
            return np.add.reduceat(self._dense[None] * alpha[:, None, :], self._offsets[:-1], axis=2)
        n_fields = len(alpha)
        out = np.zeros((n_fields, self.shape[0] * self.shape[1]))
        out[:, self._key] = _block_sums(self.chord, self.seg, self._lane, self._blocks, np.ascontiguousarray(alpha))
        return out.reshape(n_fields, *self.shape)


@numba.njit(cache=True)
def _block_layout(point, seg, offsets):
    """The (q, r) blocks of the nonzero chords (``point``, ``seg``, by point then segment, so each
    block's terms are consecutive): each block's key q N + r, in ascending order; each term's part
    in numpy's sum of its block (-1 x_0, 0..7 its lane in P, 8 after the lanes: _CoverageSums); and
    where each block's terms begin (B + 1,)."""
    n_rob, n_terms = offsets.shape[0] - 1, point.shape[0]
    robot_of = np.empty(offsets[n_rob], dtype=np.int64)
    for r in range(n_rob):
        robot_of[offsets[r] : offsets[r + 1]] = r
    key = np.empty(n_terms, dtype=np.int64)
    lane = np.empty(n_terms, dtype=np.int64)
    blocks = np.empty(n_terms + 1, dtype=np.int64)
    n_blocks = 0
    for t in range(n_terms):
        r = robot_of[seg[t]]
        k = point[t] * n_rob + r
        if n_blocks == 0 or k != key[n_blocks - 1]:
            key[n_blocks] = k
            blocks[n_blocks] = t
            n_blocks += 1
        i = seg[t] - offsets[r] - 1  # index in x_1..x_L; -1 for x_0
        rest = offsets[r + 1] - offsets[r] - 1
        laned_end = rest - rest % 8 if rest >= 8 else 0  # P's lanes hold x_1..x_{laned_end}
        lane[t] = -1 if i < 0 else (i % 8 if i < laned_end else 8)
    blocks[n_blocks] = n_terms
    return key[:n_blocks].copy(), lane, blocks[: n_blocks + 1].copy()


@numba.njit(cache=True)
def _block_sums(chord, seg, lane, blocks, alpha):
    """(K, B) numpy's x_0 + P(x_1..x_L) of each block's nonzero terms x = chord * alpha[k, seg] (see
    _CoverageSums): the lanes' running sums, their tree, the terms after them one by one, then x_0.
    Compiled without fast-math: the additions in this order, no other."""
    n_fields, n_blocks = alpha.shape[0], len(blocks) - 1
    out = np.empty((n_fields, n_blocks))
    r = np.empty(8)
    for k in range(n_fields):
        for b in range(n_blocks):
            r[:] = 0.0
            head = 0.0
            e, end = blocks[b], blocks[b + 1]
            while e < end and lane[e] < 8:  # x_0 first, then the lanes' terms in order
                x = chord[e] * alpha[k, seg[e]]
                if lane[e] < 0:
                    head = x
                else:
                    r[lane[e]] += x
                e += 1
            res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
            while e < end:
                res += chord[e] * alpha[k, seg[e]]
                e += 1
            out[k, b] = head + res
    return out


# --------------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------------
class SpeedLPStatus(str, enum.Enum):
    """Outcome of a speed-LP solve; compares equal to its string value."""

    OPTIMAL = "optimal"
    NO_POINTS_OF_INTEREST = "no_points_of_interest"  # no phi > 0: every speed profile is stable
    FAILED = "failed"  # the solver did not reach an optimum (see SpeedProfile.solver_status)


@dataclass(frozen=True)
class SpeedProfile:
    """Optimal speeds, margin and margin gradient for one field; arrays are read-only.

    Attributes:
        inverse_speeds: per robot, (n_r,) alpha_rj in s per unit length on segment j -> j+1.
        periods: (N,) T_r = sum_j alpha_rj L_rj in s. Of the optimal profiles (y fixes alpha only up
            to a common factor per robot within the speed bounds) the shortest period is reported.
        margin: S = s*, the stability margin in phi units per s; +inf without points of interest,
            nan when the solve failed.
        coverage_times: (N, m) tau_r(q) in s per cycle, for every point passed in (phi > 0 or not).
        margin_gradients: per robot, (n_r, 2) dS/dp_i^r from the LP duals; zeros when there is no
            point of interest (S = inf whatever the paths), nan when not requested or the solve failed.
        status: SpeedLPStatus.
        solver_status: HiGHS's model status string, for the log.
        critical_points: indices into the points passed in whose constraint has a nonzero dual:
            the points that pin the margin.
        degenerate: the optimal basis is primal or dual degenerate, so S may have a kink here and
            the gradient is the current basis's one-sided value (paper Remark III.1).
        simplex_iterations: HiGHS simplex iterations of this solve (small after a warm start).
        basis_of: the field (index into solve_fields' phis) whose simplex solve found the optimal
            basis used here: this field's own index, or an earlier field's whose basis stayed
            feasible for this one (no simplex run; see the module docstring); -1 without a solve.
    """

    inverse_speeds: tuple[np.ndarray, ...]
    periods: np.ndarray
    margin: float
    coverage_times: np.ndarray
    margin_gradients: tuple[np.ndarray, ...]
    status: SpeedLPStatus
    solver_status: str
    critical_points: np.ndarray
    degenerate: bool
    simplex_iterations: int
    basis_of: int = -1

    @property
    def ok(self) -> bool:
        """True when the speeds are the LP optimum (or no point of interest needs them)."""
        return self.status is not SpeedLPStatus.FAILED

    def speeds(self, robot: int) -> np.ndarray:
        """(n_r,) speed on each segment of ``robot``'s path, in environment units per s."""
        if not 0 <= robot < len(self.inverse_speeds):
            raise ValueError(f"robot must be in [0, {len(self.inverse_speeds)}), got {robot}")
        return 1.0 / self.inverse_speeds[robot]


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class _Problem:
    """Validated inputs, flattened: segments of all robots one after another."""

    starts: np.ndarray  # (S, 2)
    ends: np.ndarray  # (S, 2)
    sizes: tuple[int, ...]  # n_r
    offsets: np.ndarray  # (N + 1,) segment index where robot r begins
    next_waypoint: np.ndarray  # (S,) flat index of the waypoint segment s ends at
    poi: np.ndarray  # (m, 2)
    parts: tuple[slice, ...]  # robot r's segments in the flat arrays
    robot: np.ndarray  # (S,) the robot of each segment


@functools.lru_cache(maxsize=16)
def _layout(sizes: tuple[int, ...]):
    """(offsets, next_waypoint, parts, robot) of closed paths of ``sizes`` waypoints, read-only: a
    function of the sizes alone, which the planner keeps from step to step."""
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    index = np.arange(offsets[-1])
    first = np.repeat(offsets[:-1], sizes)
    next_waypoint = np.where(index + 1 == np.repeat(offsets[1:], sizes), first, index + 1)  # closed paths
    robot = np.repeat(np.arange(len(sizes)), sizes)
    parts = tuple(slice(a, b) for a, b in zip(offsets[:-1].tolist(), offsets[1:].tolist()))
    for a in (offsets, next_waypoint, robot):
        a.setflags(write=False)
    return offsets, next_waypoint, parts, robot


def _checked_paths(paths: list) -> list[np.ndarray]:
    """Each robot's path as a float (n_r, 2) array of finite values and n_r >= 2, or the ValueError
    naming the first that is not."""
    arrays = []
    for r, p in enumerate(paths):
        a = finite_array(f"waypoints[{r}]", p, (None, 2))
        if a.shape[0] < 2:
            raise ValueError(f"waypoints[{r}] needs at least 2 waypoints for a closed path, got {a.shape[0]}")
        arrays.append(a)
    return arrays


def _problem(waypoints: Sequence[np.ndarray], poi) -> _Problem:
    if isinstance(waypoints, np.ndarray) and waypoints.ndim == 3:
        waypoints = list(waypoints)  # (N, n, 2) is accepted as N paths of n waypoints
    try:
        paths = list(waypoints)
    except TypeError:
        raise ValueError("waypoints must be a sequence of (n_r, 2) arrays, one per robot") from None
    if not paths:
        raise ValueError("waypoints must hold at least one robot's path")
    # The planner's paths are float (n_r, 2) arrays: checked all at once, the first bad one named by
    # _checked_paths; anything else goes through it path by path.
    plain = all(type(p) is np.ndarray and p.dtype == np.float64 and p.ndim == 2 and p.shape[1] == 2
                and p.shape[0] >= 2 for p in paths)  # fmt: skip
    starts = np.concatenate(paths) if plain else None
    if starts is None or not np.isfinite(starts).all():
        starts = np.concatenate(_checked_paths(paths))
    sizes = tuple(len(p) for p in paths)
    offsets, next_waypoint, parts, robot = _layout(sizes)
    ends = starts[next_waypoint]
    d = ends - starts
    path_length = np.add.reduceat(np.hypot(d[:, 0], d[:, 1]), offsets[:-1])
    if not np.all(path_length > 0.0):
        r = int(np.flatnonzero(~(path_length > 0.0))[0])
        raise ValueError(f"waypoints[{r}] is a path of zero length: its period is undefined")
    poi = finite_array("poi", poi, (None, 2))
    return _Problem(starts, ends, sizes, offsets, next_waypoint, poi, parts, robot)


# --------------------------------------------------------------------------------------------------
# The LP
# --------------------------------------------------------------------------------------------------
_INF = highspy.kHighsInf


def _new_highs():
    """A HiGHS instance with all output off.

    highspy.Highs's own constructor enables its callbacks, which prints the version banner on
    stdout before output_flag can be set (it would corrupt `mjtestbed bench --json`); the bare
    binding it derives from has the same solver methods and prints nothing.
    """
    core = getattr(getattr(highspy, "_core", None), "_Highs", None)
    h = core() if core is not None else highspy.Highs()
    h.setOptionValue("output_flag", False)
    # With threads = 0 (the default) every run() asks the operating system how many cores there are
    # (several files opened and read under /sys: ~0.2 ms of a ~0.3 ms warm run of the swarm's LP). The
    # primal simplex is serial, so the count of HiGHS's task scheduler does not enter the solve.
    h.setOptionValue("threads", 1)
    return h


def _run_highs(h) -> None:
    """h.run(), with threads = 1 (_new_highs) unless HiGHS's scheduler runs with another count.

    The scheduler is one per thread, started by the first run() in it; a run whose threads option
    differs from its count fails before solving (kError, model status kNotset). That happens only
    when another HiGHS instance started it with threads != 1: this instance then takes the default.
    """
    if h.run() == highspy.HighsStatus.kError and h.getModelStatus() == _NOTSET and h.getOptionValue("threads")[1]:
        h.setOptionValue("threads", 0)
        h.run()


_OPTIMAL = highspy.HighsModelStatus.kOptimal
_NOTSET = highspy.HighsModelStatus.kNotset
_HIGHS_OK = highspy.HighsStatus.kOk


class SpeedLP:
    """The speed LP with one persistent HiGHS instance.

    Columns: u = y - t/v_max (all robots' segments, robot by robot), t (N), s. Rows: one coverage
    row per point passed in (a free row where phi <= 0, so the LP keeps its size while the set of
    points of interest changes), one period row per robot, one upper speed bound per segment (see
    _load). A re-solve of the same sizes starts from the previous optimal basis. For several fields
    over the same paths (each robot's estimate and the truth) call :meth:`solve_fields`: it builds
    the LP once, answers a field from the optimal basis of the field solved before it where that
    basis stays optimal (module docstring), and keeps one basis per field, so a field that needs
    its own simplex run warm-starts from its own last optimal basis.
    """

    def __init__(
        self,
        *,
        rho: float,
        consumption_rate: float | np.ndarray,
        v_min: float,
        v_max: float,
        half_chord_floor: float = DEFAULT_HALF_CHORD_FLOOR,
        warm_start: bool = True,
        share_bases: bool = True,
        iteration_limit: int | None = None,
    ):
        """
        Args:
            rho: footprint radius, environment units, > 0.
            consumption_rate: c, scalar or (N,) per robot, phi units per s while covering, > 0.
            v_min, v_max: speed bounds, environment units per s, 0 < v_min < v_max.
            half_chord_floor: tangent cap of the chord derivative (see chord_length_gradients).
            warm_start: start each re-solve of the same sizes from the previous optimal basis.
            share_bases: in :meth:`solve_fields`, answer a field from the optimal basis of the last
                field solved before it when that basis stays feasible (module docstring); False
                runs the simplex for every field (the reference the tests hold the sharing to).
            iteration_limit: optional cap on simplex iterations (a real-time guard); a solve that
                hits it is reported as FAILED.
        """
        self.rho = positive("rho", rho)
        c = np.asarray(consumption_rate, dtype=float)
        if c.ndim > 1 or not np.all(np.isfinite(c)) or not np.all(c > 0.0):
            raise ValueError(f"consumption_rate must be a positive scalar or (N,) array, got {consumption_rate!r}")
        self.consumption_rate = c
        self.v_min = positive("v_min", v_min)
        self.v_max = positive("v_max", v_max)
        if not self.v_min < self.v_max:
            raise ValueError(f"v_min must be below v_max, got v_min={v_min}, v_max={v_max}")
        self.half_chord_floor = positive("half_chord_floor", half_chord_floor)
        if iteration_limit is not None and (int(iteration_limit) != iteration_limit or iteration_limit < 0):
            raise ValueError(f"iteration_limit must be a non-negative integer or None, got {iteration_limit!r}")
        self.warm_start = bool(warm_start)
        self.share_bases = bool(share_bases)
        self._highs = _new_highs()
        # A ~140-row LP: presolve costs more than it saves, and it would drop a supplied basis.
        self._highs.setOptionValue("presolve", "off")
        # Primal simplex: ~20% faster than the default dual here, cold and warm (BENCHMARKS.md).
        self._highs.setOptionValue("simplex_strategy", 4)
        if iteration_limit is not None:
            self._highs.setOptionValue("simplex_iteration_limit", int(iteration_limit))
        # a shared basis's vertex must be as feasible as HiGHS's own solves are (_from_basis)
        self._feasibility_tolerance = float(self._highs.getOptionValue("primal_feasibility_tolerance")[1])
        self._bases: dict[int, object] = {}  # field slot -> its last optimal HiGHS basis
        self._shape: tuple | None = None  # (m, n_r per robot) the stored bases belong to
        self._bounds: tuple[np.ndarray, np.ndarray] | None = None  # column then row bounds, loaded LP
        # The last call's inputs and answer: a call with identical inputs (paths held still, as in
        # the learning phase) returns it without a solve; HiGHS would find the same basis again.
        self._last: tuple | None = None

    # -- public ----------------------------------------------------------------------------------
    def solve(
        self, waypoints: Sequence[np.ndarray], poi: np.ndarray, phi: np.ndarray, *, gradients: bool = True
    ) -> SpeedProfile:
        """Optimal speed profile for the field ``phi`` on the points ``poi``.

        Args:
            waypoints: N arrays (n_r, 2), closed paths in environment units (segment j is waypoint
                j -> j+1, the last one wraps to 0). An (N, n, 2) array is accepted too.
            poi: (m, 2) points; only those with phi > 0 are points of interest (constraints).
            phi: (m,) growth rates at ``poi``.
            gradients: also compute dS/dp for every waypoint (the envelope theorem, no extra solve).
        """
        prob = _problem(waypoints, poi)
        phi = finite_array("phi", phi, (prob.poi.shape[0],))
        return self._solve(prob, phi[None, :], (bool(gradients),))[0]

    def solve_fields(
        self, waypoints: Sequence[np.ndarray], poi: np.ndarray, phis: np.ndarray, *,
        gradients: bool | Sequence[bool] = True,
    ) -> tuple[SpeedProfile, ...]:  # fmt: skip
        """One profile per field over the same paths and points (e.g. each robot's estimate and
        the truth): chord lengths and the LP matrix are built once; field k is answered from the
        optimal basis of the last field solved before it when that basis is optimal for field k
        too (``share_bases``; no simplex run: SpeedProfile.basis_of), else solved, warm-started
        from field k's optimal basis of the previous call.

        Args:
            waypoints, poi: as in :meth:`solve`.
            phis: (K, m) growth rates, one row per field.
            gradients: as in :meth:`solve`, for all fields or (K,) one flag per field.
        """
        prob = _problem(waypoints, poi)
        phis = finite_array("phis", phis, (None, prob.poi.shape[0]))
        flags = np.broadcast_to(np.asarray(gradients, dtype=bool), (phis.shape[0],))
        return self._solve(prob, phis, tuple(bool(f) for f in flags))

    def _solve(self, prob: _Problem, phis: np.ndarray, gradients: tuple[bool, ...]) -> tuple[SpeedProfile, ...]:
        inputs = (prob.sizes, gradients, prob.starts, prob.poi, phis)
        last = self._last
        if last is not None and last[0][:2] == inputs[:2] and all(
                a.shape == b.shape and np.array_equal(a, b) for a, b in zip(last[0][2:], inputs[2:])):
            return last[1]
        profiles = self._solve_new(prob, phis, gradients)
        self._last = (inputs[:2] + tuple(a.copy() for a in inputs[2:]), profiles)
        return profiles

    def _solve_new(self, prob: _Problem, phis: np.ndarray, gradients: tuple[bool, ...]) -> tuple[SpeedProfile, ...]:
        c_robot = self._robot_consumption(prob)
        c_seg = np.repeat(c_robot, prob.sizes)
        geo = _chord_geometry(prob.starts, prob.ends, prob.poi, self.rho)
        sums = _CoverageSums(geo.chord, prob.offsets, prob.sizes, geo.covered)
        shape = (prob.poi.shape[0], prob.sizes)
        if shape != self._shape:  # stored bases are for another LP size
            self._bases, self._shape = {}, shape
        profiles: list[SpeedProfile | None] = [None] * len(phis)
        optimal = []  # (slot, its vertex, the vertex's values for it, status, iterations, basis_of)
        loaded = False
        vertex = None  # the last simplex solve of this call: its basis may serve the fields after it
        # First the vertex of every field, in order (a field that needs its own simplex run makes
        # its basis the one the next fields try), then the fields' profiles all at once.
        active = phis > 0.0
        any_active = active.any(axis=1).tolist()
        cover_lowers = np.where(active, phis, -_INF)  # rows with phi <= 0 stay free: no constraint
        for slot, cover_lower in enumerate(cover_lowers):
            if not any_active[slot]:
                profiles[slot] = self._without_points_of_interest(prob, geo, sums)
                continue
            if not loaded:
                self._load(prob, geo, sums, c_seg)
                loaded = True
            values = self._from_basis(prob, vertex, cover_lower) if self.share_bases and vertex is not None else None
            if values is None:
                solved, status, iters = self._run(prob, cover_lower, slot)
                if solved is None:
                    vertex = None  # HiGHS no longer holds the last vertex's factorisation
                    profiles[slot] = self._failed(prob, geo, sums, status, iters)
                    continue
                vertex, values, origin = solved, solved.values, slot
            else:
                self._bases[slot] = vertex.basis  # optimal here too: the next call warm-starts from it
                status, iters, origin = _OPTIMAL, 0, vertex.slot
            optimal.append((slot, vertex, values, cover_lower, status, iters, origin))
        if optimal:
            self._optimal_profiles(prob, geo, sums, c_robot, c_seg, phis, gradients, optimal, profiles)
        return tuple(profiles)

    def _optimal_profiles(self, prob, geo, sums, c_robot, c_seg, phis, gradients, optimal, profiles) -> None:
        """The profiles of the fields with an optimal vertex, into ``profiles``. The fields are stacked
        (K, ...) and each step is one numpy call for all of them: the same elementwise operations and
        per-row reductions as one field at a time (so the same bits), without K times numpy's call cost."""
        n_seg, n_rob = prob.starts.shape[0], len(prob.sizes)
        n_col = n_seg + n_rob + 1
        values = np.array([o[2] for o in optimal])  # (K, columns then rows); np.array is a third of np.stack here
        degenerate = _degenerate_vertices(values, np.array([o[1].duals for o in optimal]), *self._bounds,
                                          np.array([o[3] for o in optimal]), n_col, _DEGENERACY_TOLERANCE)
        y, alpha, periods = self._speeds(prob, geo, values)
        tau = sums.times(alpha)  # (K, m, N)
        grads = np.full((len(optimal), n_seg, 2), np.nan)  # not computed: no silent zeros
        sharing: dict[int, tuple] = {}  # the fields with gradients by the vertex they share
        for k, o in enumerate(optimal):
            if gradients[o[0]]:
                sharing.setdefault(id(o[1]), (o[1], []))[1].append(k)
        for vertex, ks in sharing.values():
            grads[ks] = self._margin_gradients(prob, geo, c_seg, y[ks], vertex.row_duals,
                                               vertex.gradient_terms(self, prob, geo))
        # tau_r / T_r, invariant to the choice of period; each field's (N, m) laid out as tau[k].T, so
        # that the matrix-vector product per field is the BLAS call of one field alone
        ratio = tau.transpose(0, 2, 1) / periods[:, :, None]
        field_phis = phis[[o[0] for o in optimal]]
        slack = c_robot @ ratio - field_phis  # (K, m)
        # the margin of the speeds returned (= s* to round-off): the least slack over the points of interest
        margins = np.where(field_phis > 0.0, slack, np.inf).min(axis=1).tolist()
        coverage = _frozen(tau.transpose(0, 2, 1))
        periods = _frozen(periods)
        speeds, gradient_parts = self._split_fields(prob, _frozen(alpha)), self._split_fields(prob, _frozen(grads))
        critical = {id(o[1]): _frozen(np.asarray(o[1].critical_points, dtype=int)) for o in optimal}
        status_text = self._highs.modelStatusToString(_OPTIMAL)
        for k, (slot, vertex, _, _, status, iters, origin) in enumerate(optimal):
            profiles[slot] = SpeedProfile(
                inverse_speeds=speeds[k],
                periods=periods[k],
                margin=margins[k],
                coverage_times=coverage[k],
                margin_gradients=gradient_parts[k],
                status=SpeedLPStatus.OPTIMAL,
                solver_status=status_text if status == _OPTIMAL else self._highs.modelStatusToString(status),
                critical_points=critical[id(vertex)],
                degenerate=bool(degenerate[k]),
                simplex_iterations=iters,
                basis_of=origin,
            )

    # -- LP assembly and solve ---------------------------------------------------------------------
    def _robot_consumption(self, prob: _Problem) -> np.ndarray:
        n_rob = len(prob.sizes)
        c = self.consumption_rate
        if c.ndim == 1 and c.shape[0] != n_rob:
            raise ValueError(f"consumption_rate has {c.shape[0]} entries but there are {n_rob} robots")
        return np.broadcast_to(c, (n_rob,)).astype(float)

    def _matrix(self, prob: _Problem, geo: _ChordGeometry, sums: _CoverageSums, c_seg: np.ndarray):
        """Column-wise (CSC) constraint matrix in the shifted variables u = y - t/v_max (see _load):
        ((rows, cols), column starts, row indices, values)."""
        m, n_seg, n_rob = prob.poi.shape[0], prob.starts.shape[0], len(prob.sizes)
        cover_t = sums.times(c_seg[None])[0] / self.v_max  # (m, N): t's share, sum_j c_r l_rj(q) / v_max
        path_t = np.add.reduceat(geo.length, prob.offsets[:-1]) / self.v_max
        kappa = 1.0 / self.v_min - 1.0 / self.v_max
        start, index, value = _csc_matrix(sums.point, sums.seg, sums.chord, c_seg, cover_t, path_t, geo.length,
                                          prob.offsets, m, -kappa)
        return (m + n_rob + n_seg, n_seg + n_rob + 1), start, index, value

    def _load(self, prob: _Problem, geo: _ChordGeometry, sums: _CoverageSums, c_seg: np.ndarray) -> None:
        """Pass the LP of these paths to HiGHS, coverage rows still free (set per field in _run).

        The lower speed bound is a column bound after the shift y = u + t/v_max, u >= 0, which
        saves one row per segment (y - t/v_max >= 0). The rows are the LP of the module docstring:
        coverage (m), period (N), and the upper speed bound u - (1/v_min - 1/v_max) t <= 0 (S); the
        coefficients of t in the first two blocks are those of y times 1/v_max, so the envelope
        formula in y is unchanged (d A . x = d l . y).
        """
        (n_row, n_col), start, index, value = self._matrix(prob, geo, sums, c_seg)
        m, n_seg, n_rob = prob.poi.shape[0], prob.starts.shape[0], len(prob.sizes)
        cost = np.zeros(n_col)
        cost[-1] = 1.0
        col_lower = np.zeros(n_col)
        col_lower[-1] = -_INF
        col_upper = np.full(n_col, _INF)
        row_lower = np.concatenate([np.full(m, -_INF), np.ones(n_rob), np.full(n_seg, -_INF)])
        row_upper = np.concatenate([np.full(m, _INF), np.ones(n_rob), np.zeros(n_seg)])
        self._highs.passModel(
            n_col, n_row, len(value), int(highspy.MatrixFormat.kColwise), int(highspy.ObjSense.kMaximize), 0.0,
            cost, col_lower, col_upper, row_lower, row_upper, start, index, value,
            np.zeros(n_col, dtype=np.int32),  # integrality: all continuous
        )  # fmt: skip
        self._bounds = (np.concatenate([col_lower, row_lower]), np.concatenate([col_upper, row_upper]))

    def _run(self, prob: _Problem, cover_lower: np.ndarray, slot: int):
        """Solve the loaded LP for one field (its coverage rows' lower bounds); returns (its
        _Vertex or None if not optimal, model status, iterations). ``slot`` names the field whose
        previous optimal basis starts the solve."""
        h = self._highs
        m = prob.poi.shape[0]
        rows, free = self._cover_rows(m)
        h.changeRowsBounds(m, rows, cover_lower, free)
        basis = self._bases.get(slot)
        if not self.warm_start:
            h.clearSolver()  # otherwise HiGHS would start from the last field's basis
        elif basis is not None:
            h.setBasis(basis)
        _run_highs(h)
        status = h.getModelStatus()
        iters = int(h.getInfoValue("simplex_iteration_count")[1])
        if status != _OPTIMAL:
            self._bases.pop(slot, None)
            h.clearSolver()  # the next field starts clean
            return None, status, iters
        sol = h.getSolution()
        self._bases[slot] = basis = h.getBasis()
        values = np.concatenate([sol.col_value, sol.row_value])
        duals = np.concatenate([sol.col_dual, sol.row_dual])
        return _Vertex(self, prob, slot, cover_lower, values, duals, basis), status, iters

    @staticmethod
    @functools.lru_cache(maxsize=4)
    def _cover_rows(m: int) -> tuple[np.ndarray, np.ndarray]:
        """(the coverage rows' indices, their upper bounds +inf), read-only, for changeRowsBounds."""
        rows, free = np.arange(m, dtype=np.int32), np.full(m, _INF)
        rows.setflags(write=False)
        free.setflags(write=False)
        return rows, free

    def _from_basis(self, prob: _Problem, vertex: "_Vertex", cover_lower: np.ndarray) -> np.ndarray | None:
        """The vertex of ``vertex``'s basis for the coverage bounds ``cover_lower`` (columns then
        rows), or None when that basis is not optimal for them.

        Only the bounds of the coverage rows the basis holds nonbasic (at phi) enter its vertex, so
        x' = x + B^-1 d with d their change; the duals, and with them dual feasibility, are those of
        the basis whatever the bounds. So the basis is optimal for the new bounds if and only if x'
        is within every bound (HiGHS's primal feasibility tolerance, the one its own solve accepts)
        and none of the held rows became free. Only the basic variables need the check: the
        nonbasic ones keep the values and bounds HiGHS certified, and the held rows sit at their new
        bound. The FTRAN reuses HiGHS's factorisation of the basis: the HiGHS model has not been
        touched since it solved ``vertex``.
        """
        rhs = _held_bound_change(cover_lower, *vertex.held_rows)
        if rhs is None:
            return None  # a row the basis holds at its bound has no bound here, or a free nonbasic row gained one
        step = None
        if rhs.shape[0]:  # else the same bounds (estimates that agree exactly): the same vertex, bit for bit
            status, step = self._highs.getBasisSolve(rhs)
            if status != _HIGHS_OK:
                return None
        return _shifted_vertex(step, rhs, cover_lower, *vertex.shift)

    # -- post-processing -----------------------------------------------------------------------------
    @staticmethod
    def _split(prob: _Problem, flat: np.ndarray) -> list[np.ndarray]:
        return [flat[part] for part in prob.parts]

    @staticmethod
    def _split_fields(prob: _Problem, stacked: np.ndarray) -> list[tuple[np.ndarray, ...]]:
        """Each robot's part of each field's row of ``stacked`` (K, S, ...): K tuples of N views.
        Robots of equal waypoint counts: the rows of one reshape (the views the slices give, in one
        C loop)."""
        sizes = prob.sizes
        if len(set(sizes)) == 1:
            return [tuple(row) for row in stacked.reshape(len(stacked), len(sizes), sizes[0], *stacked.shape[2:])]
        return [tuple(row[part] for part in prob.parts) for row in stacked]

    def _speeds(self, prob: _Problem, geo: _ChordGeometry, values: np.ndarray):
        """(y (K, S), alpha (K, S), T (K, N)) of K vertices (K, columns then rows): y = u + t / v_max,
        the inverse speeds alpha and the periods T."""
        y, alpha = _inverse_speed_kernel(values, prob.robot, prob.offsets, geo.length, self.v_max,
                                         1.0 / self.v_max, 1.0 / self.v_min)
        return y, alpha, np.add.reduceat(alpha * geo.length, prob.offsets[:-1], axis=1)

    def _gradient_terms(self, prob: _Problem, geo: _ChordGeometry, row_dual: np.ndarray):
        """What dS/dp needs of a basis besides x: the covered (point, segment) pairs of the coverage
        rows with a nonzero dual, and the chord derivatives there (shared by the fields one basis serves)."""
        lam = row_dual[: prob.poi.shape[0]]
        point, seg = geo.covered
        critical = lam[point] != 0.0
        point, seg = point[critical], seg[critical]
        return point, seg, *_chord_gradients(geo, point, seg, self.rho, self.half_chord_floor)

    def _margin_gradients(self, prob, geo, c_seg, y, row_dual, terms=None) -> np.ndarray:
        """dS/dp (K, S, 2), waypoints stacked, of K fields' y (K, S) that share one basis (its row duals)."""
        m = prob.poi.shape[0]
        point, seg, d_start, d_end = self._gradient_terms(prob, geo, row_dual) if terms is None else terms
        return _margin_gradient_sums(point, seg, row_dual[:m], row_dual[m : m + len(prob.sizes)], c_seg,
                                     np.ascontiguousarray(y), d_start, d_end, geo.direction, prob.next_waypoint,
                                     prob.robot)

    def _uniform(self, prob: _Problem, geo: _ChordGeometry, sums: _CoverageSums):
        alpha = np.full((1, prob.starts.shape[0]), 1.0 / self.v_max)
        periods = np.add.reduceat(alpha * geo.length, prob.offsets[:-1], axis=1)
        return alpha[0], periods[0], sums.times(alpha)[0].T

    def _profile(
        self, prob, alpha, periods, tau, margin, grads, status, *,
        solver_status="", critical_points=(), degenerate=False, simplex_iterations=0, basis_of=-1,
    ) -> SpeedProfile:  # fmt: skip
        """A SpeedProfile from the flat alpha (S,) and dS/dp (S, 2): each robot's part a read-only view."""
        return SpeedProfile(
            inverse_speeds=tuple(self._split(prob, _frozen(alpha))),
            periods=_frozen(periods),
            margin=margin,
            coverage_times=_frozen(tau),
            margin_gradients=tuple(self._split(prob, _frozen(grads))),
            status=status,
            solver_status=solver_status,
            critical_points=_frozen(np.asarray(critical_points, dtype=int)),
            degenerate=degenerate,
            simplex_iterations=simplex_iterations,
            basis_of=basis_of,
        )

    def _without_points_of_interest(self, prob: _Problem, geo: _ChordGeometry, sums: _CoverageSums) -> SpeedProfile:
        # Nothing to sense: S = -max over an empty set = +inf; fly the shortest period.
        alpha, periods, tau = self._uniform(prob, geo, sums)
        grads = np.zeros((prob.starts.shape[0], 2))
        return self._profile(prob, alpha, periods, tau, math.inf, grads, SpeedLPStatus.NO_POINTS_OF_INTEREST)

    def _failed(self, prob: _Problem, geo: _ChordGeometry, sums: _CoverageSums, status, iters: int) -> SpeedProfile:
        # A flyable fallback (v_max everywhere), but margin and gradients nan: no silent wrong number.
        text = self._highs.modelStatusToString(status)
        warnings.warn(f"speed LP not solved ({text}); falling back to v_max everywhere", RuntimeWarning, stacklevel=4)
        alpha, periods, tau = self._uniform(prob, geo, sums)
        grads = np.full((prob.starts.shape[0], 2), np.nan)
        return self._profile(
            prob, alpha, periods, tau, math.nan, grads, SpeedLPStatus.FAILED,
            solver_status=text, degenerate=True, simplex_iterations=iters,
        )  # fmt: skip


@numba.njit(cache=True)
def _csc_matrix(point, seg, chord, c_seg, cover_t, path_t, length, offsets, m, minus_kappa):
    """(column starts, row indices, values) of the speed LP's matrix (SpeedLP._matrix, _load).

    Columns: u_j (S), t_r (N), s. Rows: coverage q (m), period r (N), upper speed bound j (S). Column
    u_j holds c_r l_rj(q) on the coverage rows it covers (the nonzero chords ``point``, ``seg``,
    ``chord``, by point then segment, and their products with c; a product that underflows to 0 is
    left out), then L_j on its period row (a moving segment), then 1 on its bound row; column t_r
    holds ``cover_t`` (m, N) on the coverage rows where it is nonzero, ``path_t`` on its period row,
    -kappa on the bound rows of its segments; s holds -1 on every coverage row. Within each column
    the rows ascend: the layout (and the bits) of the numpy assembly it replaces, a stable sort by
    column of those blocks (tests/test_speed_lp_compiled.py)."""
    n_seg, n_rob = length.shape[0], path_t.shape[0]
    n_col = n_seg + n_rob + 1
    count = np.zeros(n_col, dtype=np.int64)
    for i in range(point.shape[0]):
        if chord[i] * c_seg[seg[i]] != 0.0:
            count[seg[i]] += 1
    for j in range(n_seg):
        count[j] += 2 if length[j] > 0.0 else 1
    for r in range(n_rob):
        for q in range(m):
            if cover_t[q, r] != 0.0:
                count[n_seg + r] += 1
        count[n_seg + r] += 1 + offsets[r + 1] - offsets[r]
    count[n_col - 1] = m
    start = np.zeros(n_col + 1, dtype=np.int32)
    for c in range(n_col):
        start[c + 1] = start[c] + count[c]
    index = np.empty(start[n_col], dtype=np.int32)
    value = np.empty(start[n_col])
    at = start[:n_col].astype(np.int64)
    for i in range(point.shape[0]):  # by point: each column's coverage rows ascend
        x = chord[i] * c_seg[seg[i]]
        if x != 0.0:
            j = seg[i]
            index[at[j]], value[at[j]] = point[i], x
            at[j] += 1
    for r in range(n_rob):
        for j in range(offsets[r], offsets[r + 1]):
            if length[j] > 0.0:
                index[at[j]], value[at[j]] = m + r, length[j]
                at[j] += 1
            index[at[j]], value[at[j]] = m + n_rob + j, 1.0
            at[j] += 1
        c = n_seg + r
        for q in range(m):
            if cover_t[q, r] != 0.0:
                index[at[c]], value[at[c]] = q, cover_t[q, r]
                at[c] += 1
        index[at[c]], value[at[c]] = m + r, path_t[r]
        at[c] += 1
        for j in range(offsets[r], offsets[r + 1]):
            index[at[c]], value[at[c]] = m + n_rob + j, minus_kappa
            at[c] += 1
    c = n_col - 1
    for q in range(m):
        index[at[c] + q], value[at[c] + q] = q, -1.0
    return start, index, value


class _Vertex:
    """An optimal basic solution of the loaded LP for one field, with what re-using its basis for
    another field's bounds needs (SpeedLP._from_basis)."""

    def __init__(self, lp: SpeedLP, prob: _Problem, slot: int, cover_lower, values, duals, basis):
        self.slot = slot  # the field it was solved for
        self.cover_lower = cover_lower  # (m,) that field's coverage lower bounds
        self.values = values  # column values then row activities
        self.duals = duals  # column duals then row duals
        self.basis = basis
        _, basic = lp._highs.getBasicVariables()  # HiGHS's order of B^-1's rows: j >= 0 column, -1 - i row i
        n_col, m = len(values) - len(basic), prob.poi.shape[0]
        self.row_duals = duals[n_col:]
        self.critical_points = np.flatnonzero(self.row_duals[:m] != 0.0)  # the rows whose dual pins the margin
        (self.basic_at, self.basic_sign, self.basic_cover, self.held, self.free_nonbasic, self.cover_rows,
         self.basic_lower, self.basic_upper) = _basis_layout(np.asarray(basic, dtype=np.int64), cover_lower, n_col,
                                                             *lp._bounds, lp._feasibility_tolerance)
        self.held_bound, self.held_at = cover_lower[self.held], n_col + self.held
        # SpeedLP._from_basis's kernels' arguments, in their order
        self.held_rows = (self.held, self.held_bound, self.free_nonbasic, len(self.row_duals))
        self.shift = (values, self.basic_at, self.basic_sign, self.held, self.held_at, self.basic_lower,
                      self.basic_upper, self.basic_cover, self.cover_rows, lp._feasibility_tolerance)
        self._terms = None

    def gradient_terms(self, lp: SpeedLP, prob: _Problem, geo: _ChordGeometry):
        if self._terms is None:
            self._terms = lp._gradient_terms(prob, geo, self.row_duals)
        return self._terms


@numba.njit(cache=True)
def _margin_gradient_sums(point, seg, lam, mu, c_seg, y, d_start, d_end, direction, next_waypoint, robot):
    """dS/dp (K, W, 2) by the envelope theorem, with HiGHS's (maximise) convention dS/dA_kj = -dual_k x_j.

    A coverage row q (dual lam_q) holds c_r l_rj(q) y_rj: its covered pairs (point[i], seg[i]) with a
    nonzero dual give -lam_q c_r y_rj dl/da to segment j's start waypoint and the same with dl/db to
    its end (next_waypoint); a period row r (dual mu_r) holds L_rj y_rj with dL/db = e = -dL/da.
    Each waypoint's sum adds its terms in the order of one np.bincount over the concatenated
    (start terms, end terms, -period terms, +period terms), per field and coordinate; no fast-math
    (tests/test_speed_lp.py holds it to that numpy formulation, bit for bit)."""
    n_fields, n_wp = y.shape
    grad = np.zeros((n_fields, n_wp, 2))
    for k in range(n_fields):
        for c in range(2):
            for i in range(point.shape[0]):
                s = seg[i]
                grad[k, s, c] += -lam[point[i]] * c_seg[s] * y[k, s] * d_start[i, c]
            for i in range(point.shape[0]):
                s = seg[i]
                grad[k, next_waypoint[s], c] += -lam[point[i]] * c_seg[s] * y[k, s] * d_end[i, c]
            for s in range(n_wp):
                grad[k, s, c] += -(-mu[robot[s]] * y[k, s] * direction[s, c])
            for s in range(n_wp):
                grad[k, next_waypoint[s], c] += -mu[robot[s]] * y[k, s] * direction[s, c]
    return grad


@numba.njit(cache=True)
def _basis_layout(basic, cover_lower, n_col, lower, upper, tol):
    """What SpeedLP._from_basis needs of an optimal basis, from HiGHS's basic variables ``basic`` (one
    per row of B^-1: j >= 0 column j, -1 - i row i's logical): where each basic variable sits in
    (columns then rows) and the sign B^-1 d moves it by (HiGHS's logical of row i is -(row activity
    i)); which of them are coverage rows, and those rows; the coverage rows the basis holds at their
    bound phi (nonbasic, bounded) and the free rows it leaves nonbasic (at 0 activity); the basic
    variables' bounds widened by HiGHS's feasibility tolerance ``tol``."""
    n_row, m = basic.shape[0], cover_lower.shape[0]
    basic_at = np.empty(n_row, dtype=np.int64)
    basic_sign = np.empty(n_row)
    basic_cover = np.zeros(n_row, dtype=np.bool_)
    row_basic = np.zeros(m, dtype=np.bool_)
    n_cover = 0
    for i in range(n_row):
        b = basic[i]
        basic_at[i] = b if b >= 0 else n_col - 1 - b
        basic_sign[i] = 1.0 if b >= 0 else -1.0
        if b < 0 and -1 - b < m:
            row_basic[-1 - b] = True
            basic_cover[i] = True
            n_cover += 1
    cover_rows = np.empty(n_cover, dtype=np.int64)
    k = 0
    for i in range(n_row):
        if basic_cover[i]:
            cover_rows[k] = basic_at[i] - n_col
            k += 1
    n_held = 0
    for q in range(m):
        if not row_basic[q] and np.isfinite(cover_lower[q]):
            n_held += 1
    held = np.empty(n_held, dtype=np.int64)
    free_nonbasic = np.empty(m - n_cover - n_held, dtype=np.int64)
    a = f = 0
    for q in range(m):
        if not row_basic[q]:
            if np.isfinite(cover_lower[q]):
                held[a] = q
                a += 1
            else:
                free_nonbasic[f] = q
                f += 1
    basic_lower = np.empty(n_row)
    basic_upper = np.empty(n_row)
    for i in range(n_row):
        basic_lower[i] = lower[basic_at[i]] - tol
        basic_upper[i] = upper[basic_at[i]] + tol
    return basic_at, basic_sign, basic_cover, held, free_nonbasic, cover_rows, basic_lower, basic_upper


@numba.njit(cache=True)
def _held_bound_change(cover_lower, held, held_bound, free_nonbasic, n_row):
    """The right-hand side change d (n_row,) that moves a basis's vertex to the coverage bounds
    ``cover_lower``: nonzero only on the rows it holds at their bound (those rows' new bound less
    the old); empty when no held bound moved; None when a held row has no bound here or a free
    nonbasic row gained one (the basis is then not this field's)."""
    for i in range(free_nonbasic.shape[0]):
        if np.isfinite(cover_lower[free_nonbasic[i]]):
            return None
    moved = False
    for i in range(held.shape[0]):
        bound = cover_lower[held[i]]
        if not np.isfinite(bound):
            return None
        moved = moved or bound - held_bound[i] != 0.0
    if not moved:
        return np.zeros(0)
    rhs = np.zeros(n_row)
    for i in range(held.shape[0]):
        rhs[held[i]] = cover_lower[held[i]] - held_bound[i]
    return rhs


@numba.njit(cache=True)
def _shifted_vertex(step, rhs, cover_lower, values, basic_at, basic_sign, held, held_at, basic_lower, basic_upper,
                    basic_cover, cover_rows, tol):
    """The vertex x' = x + B^-1 d of a basis (``step`` = B^-1 d, None for d = 0; the held rows move
    with their bound d), or None when a basic variable leaves its bounds (a basic coverage row's
    lower bound is this field's) by more than HiGHS's feasibility tolerance ``tol``."""
    out = values.copy()
    if step is not None:
        for i in range(basic_at.shape[0]):
            out[basic_at[i]] += basic_sign[i] * step[i]
        for i in range(held.shape[0]):
            out[held_at[i]] += rhs[held[i]]
    k = 0
    for i in range(basic_at.shape[0]):
        lower = basic_lower[i]
        if basic_cover[i]:
            lower = cover_lower[cover_rows[k]] - tol
            k += 1
        x = out[basic_at[i]]
        if x < lower or x > basic_upper[i]:
            return None
    return out


# |x - bound| within this (relative) of a bound counts as on it, |dual| above it as nonzero (_degenerate_vertices)
_DEGENERACY_TOLERANCE = 1e-9


@numba.njit(cache=True, error_model="numpy")  # y / t with t = 0 gives inf or nan, as numpy's division does
def _inverse_speed_kernel(values, robot, offsets, length, v_max, alpha_min, alpha_max):
    """(y, alpha), each (K, S), of K vertices' values (K, columns then rows).

    y = u + t_r / v_max, and alpha = y / t_r clipped to [1/v_max, 1/v_min] (1/v_max on a zero-length
    segment). y fixes alpha only up to t_r in [v_min max y, v_max min y]; take the largest t_r =
    v_max min_j y_rj over the moving segments, the shortest period (the fastest profile with the same
    margin): zero-length segments carry no time and are left out of that choice. One pass, the
    operations of the numpy formulation, NaN propagating as np.minimum and np.clip do
    (tests/test_speed_lp.py holds it to that formulation, bit for bit)."""
    n_fields, n_seg, n_rob = values.shape[0], robot.shape[0], offsets.shape[0] - 1
    y = np.empty((n_fields, n_seg))
    alpha = np.empty((n_fields, n_seg))
    for k in range(n_fields):
        for s in range(n_seg):
            y[k, s] = values[k, s] + values[k, n_seg + robot[s]] / v_max
        for r in range(n_rob):
            least = np.inf
            for s in range(offsets[r], offsets[r + 1]):
                if length[s] > 0.0:
                    v = y[k, s]
                    if v != v or v < least:
                        least = v
            t = v_max * least
            for s in range(offsets[r], offsets[r + 1]):
                if length[s] > 0.0:
                    a = y[k, s] / t
                    if a < alpha_min:
                        a = alpha_min
                    if a > alpha_max:
                        a = alpha_max
                    alpha[k, s] = a
                else:
                    alpha[k, s] = alpha_min
    return y, alpha


@numba.njit(cache=True)
def _degenerate_vertices(values, duals, lower, upper, cover_lower, n_col, tol):
    """Whether each of K optimal vertices (values and duals (K, columns then rows)) is primal or dual
    degenerate: one bool per vertex. ``lower``, ``upper``: the loaded LP's bounds, except the
    coverage rows' lower bounds, vertex k's own ``cover_lower[k]``.

    A basis has exactly n_col nonbasic entries, each on a bound with (generically) a nonzero dual.
    More than n_col entries within tol (1 + |x|) of a bound: a basic one sits on a bound too (primal
    degenerate, several duals are optimal). Fewer than n_col duals above tol: a nonbasic one has a
    zero dual (dual degenerate, several primals are optimal). Either way S may have a kink here.
    """
    n_fields, n, m = values.shape[0], values.shape[1], cover_lower.shape[1]
    out = np.empty(n_fields, dtype=np.bool_)
    for k in range(n_fields):
        on_bound = 0
        nonzero = 0
        for j in range(n):
            v = values[k, j]
            low = cover_lower[k, j - n_col] if n_col <= j < n_col + m else lower[j]
            scale = tol * (1.0 + abs(v))
            if abs(v - low) <= scale or abs(upper[j] - v) <= scale:
                on_bound += 1
            if abs(duals[k, j]) > tol:
                nonzero += 1
        out[k] = on_bound != n_col or nonzero != n_col
    return out


def solve_speed_lp(
    waypoints: Sequence[np.ndarray],
    poi: np.ndarray,
    phi: np.ndarray,
    *,
    rho: float,
    consumption_rate: float | np.ndarray,
    v_min: float,
    v_max: float,
    gradients: bool = True,
) -> SpeedProfile:
    """One-shot :meth:`SpeedLP.solve` (a fresh HiGHS instance, cold start). Shapes as there."""
    lp = SpeedLP(rho=rho, consumption_rate=consumption_rate, v_min=v_min, v_max=v_max)
    return lp.solve(waypoints, poi, phi, gradients=gradients)
