"""The compiled parts of mjtestbed.planning.speed_lp held to the plain numpy formulations they replace,
bit for bit (path shaping is chaotic: a rounding difference would move every later iteration).

Each reference below is the numpy code the library ran before its kernel; the tests feed both the
same inputs, from real solves where the inputs are an LP's (bases, vertices, duals)."""

from __future__ import annotations

import contextlib
import warnings

import numpy as np
import pytest
from test_speed_lp import chord_case

from mjtestbed.planning import speed_lp
from mjtestbed.planning.speed_lp import SpeedLP, _chord_geometry, _problem

KW = dict(rho=0.12, consumption_rate=10.0, v_min=0.1, v_max=1.0)


# --------------------------------------------------------------------------------------------------
# the plain formulations
# --------------------------------------------------------------------------------------------------
def plain_pair_geometry(geo, point, seg):
    """s0, h, w, start inside, end inside of the (point, segment) pairs, as numpy computed them."""
    e, a, q, n = geo.direction[seg], geo.starts[seg], geo.points[point], geo.length[seg]
    along = q[:, 0] * e[:, 0] + q[:, 1] * e[:, 1] - (a[:, 0] * e[:, 0] + a[:, 1] * e[:, 1])
    offset = q[:, 1] * e[:, 0] - q[:, 0] * e[:, 1] - (a[:, 1] * e[:, 0] - a[:, 0] * e[:, 1])
    w2 = geo.rho * geo.rho - offset * offset
    half = np.sqrt(np.where((w2 > 0.0) & (n > 0.0), w2, 0.0))
    return along, offset, half, along - half <= 0.0, along + half >= n


def plain_chord_gradients(geo, point, seg, rho, half_chord_floor):
    n = np.where(geo.length > 0.0, geo.length, 1.0)[seg]
    e = geo.direction[seg]
    nu = np.column_stack([-e[:, 1], e[:, 0]])
    covered = geo.chord[point, seg] > 0.0
    s0, h, half, start_inside, end_inside = plain_pair_geometry(geo, point, seg)
    big_e = (covered & end_inside).astype(float)
    big_i = (covered & start_inside).astype(float)
    k_s0 = big_i - big_e
    k_w = np.where(covered, 2.0 - big_e - big_i, 0.0)
    w = np.maximum(half, half_chord_floor * rho)
    c_a = h * (k_w * (1.0 - s0 / n) / w - k_s0 / n)
    c_b = h * (k_w * s0 / (n * w) + k_s0 / n)
    return -big_i[:, None] * e + c_a[:, None] * nu, big_e[:, None] * e + c_b[:, None] * nu


def plain_margin_gradients(prob, geo, c_seg, y, row_dual, terms):
    m = prob.poi.shape[0]
    lam = row_dual[:m]
    mu = row_dual[m : m + len(prob.sizes)]
    point, seg, d_start, d_end = terms
    weight = (-lam[point] * c_seg[seg] * y[:, seg])[:, :, None]
    robot = np.repeat(np.arange(len(prob.sizes)), prob.sizes)
    d_len = (-mu[robot] * y)[:, :, None] * geo.direction
    n_wp, n_fields = prob.starts.shape[0], len(y)
    index = np.concatenate([seg, prob.next_waypoint[seg], np.arange(n_wp), prob.next_waypoint])
    index = (index + n_wp * np.arange(n_fields)[:, None]).ravel()
    contrib = np.concatenate([weight * d_start, weight * d_end, -d_len, d_len], axis=1).reshape(-1, 2)
    grad = np.column_stack([np.bincount(index, contrib[:, k], minlength=n_fields * n_wp) for k in range(2)])
    return grad.reshape(n_fields, n_wp, 2)


def plain_speeds(lp, prob, geo, values):
    n_seg = prob.starts.shape[0]
    t = values[:, n_seg : n_seg + len(prob.sizes)]
    y = values[:, :n_seg] + np.repeat(t, prob.sizes, axis=1) / lp.v_max
    starts = prob.offsets[:-1]
    moving = geo.length > 0.0
    t = lp.v_max * np.minimum.reduceat(np.where(moving, y, np.inf), starts, axis=1)
    robot = np.repeat(np.arange(len(prob.sizes)), prob.sizes)
    alpha = np.where(moving, np.clip(y / t[:, robot], 1.0 / lp.v_max, 1.0 / lp.v_min), 1.0 / lp.v_max)
    return y, alpha, np.add.reduceat(alpha * geo.length, starts, axis=1)


def plain_is_degenerate(values, duals, lower, upper, n_col, tol=1e-9):
    scale = tol * (1.0 + np.abs(values))
    on_bound = (np.abs(values - lower) <= scale) | (np.abs(upper - values) <= scale)
    return (np.count_nonzero(on_bound, axis=-1) != n_col) | (np.count_nonzero(np.abs(duals) > tol, axis=-1) != n_col)


def plain_basis_layout(basic, cover_lower, n_col, bounds, tol):
    m = cover_lower.shape[0]
    basic_at = np.where(basic >= 0, basic, n_col - 1 - basic)
    basic_sign = np.where(basic >= 0, 1.0, -1.0)
    basic_cover = (basic_at >= n_col) & (basic_at < n_col + m)
    row_basic = np.zeros(m, dtype=bool)
    rows = -1 - basic[basic < 0]
    row_basic[rows[rows < m]] = True
    bounded = np.isfinite(cover_lower)
    held = np.flatnonzero(~row_basic & bounded)
    free_nonbasic = np.flatnonzero(~row_basic & ~bounded)
    cover_rows = basic_at[basic_cover] - n_col
    return (basic_at, basic_sign, basic_cover, held, free_nonbasic, cover_rows,
            bounds[0][basic_at] - tol, bounds[1][basic_at] + tol)


def plain_from_basis(lp, vertex, cover_lower):
    held = vertex.held
    bound = cover_lower[held]
    if not np.isfinite(bound).all() or np.isfinite(cover_lower[vertex.free_nonbasic]).any():
        return None
    change = bound - vertex.held_bound
    values = vertex.values.copy()
    at = vertex.basic_at
    if change.any():
        rhs = np.zeros(len(vertex.row_duals))
        rhs[held] = change
        status, step = lp._highs.getBasisSolve(rhs)
        if status != speed_lp.highspy.HighsStatus.kOk:
            return None
        values[at] += vertex.basic_sign * step
        values[vertex.held_at] += change
    lower = vertex.basic_lower.copy()
    lower[vertex.basic_cover] = cover_lower[vertex.cover_rows] - lp._feasibility_tolerance
    basic = values[at]
    if (basic < lower).any() or (basic > vertex.basic_upper).any():
        return None
    return values


def plain_matrix(lp, prob, geo, sums, c_seg):
    m, n_seg, n_rob = prob.poi.shape[0], prob.starts.shape[0], len(prob.sizes)
    robot = np.repeat(np.arange(n_rob), prob.sizes)
    seg = np.arange(n_seg)
    by_segment = np.argsort(sums.seg, kind="stable")
    j, q = sums.seg[by_segment], sums.point[by_segment]
    cover = sums.chord[by_segment] * c_seg[j]
    j, q, cover = j[cover != 0.0], q[cover != 0.0], cover[cover != 0.0]
    cover_t = sums.times(c_seg[None])[0] / lp.v_max
    path_t = np.add.reduceat(geo.length, prob.offsets[:-1]) / lp.v_max
    qt, rt = np.nonzero(cover_t)
    moving = np.flatnonzero(geo.length > 0.0)
    kappa = 1.0 / lp.v_min - 1.0 / lp.v_max
    blocks = (
        (q, j, cover),
        (m + robot[moving], moving, geo.length[moving]),
        (m + n_rob + seg, seg, np.ones(n_seg)),
        (qt, n_seg + rt, cover_t[qt, rt]),
        (m + np.arange(n_rob), n_seg + np.arange(n_rob), path_t),
        (m + n_rob + seg, n_seg + robot, np.full(n_seg, -kappa)),
        (np.arange(m), np.full(m, n_seg + n_rob), np.full(m, -1.0)),
    )
    rows, cols, values = (np.concatenate(parts) for parts in zip(*blocks))
    order = np.argsort(cols, kind="stable")
    n_col = n_seg + n_rob + 1
    start = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=n_col))]).astype(np.int32)
    return (m + n_rob + n_seg, n_col), start, rows[order].astype(np.int32), values[order]


def plain_block_layout(point, seg, offsets, sizes):
    n_rob = len(sizes)
    sizes = np.asarray(sizes)
    robot = np.repeat(np.arange(n_rob), sizes)[seg]
    key, group = np.unique(point * n_rob + robot, return_inverse=True)
    i = seg - offsets[robot] - 1
    rest = sizes[robot] - 1
    laned_end = np.where(rest >= 8, rest - rest % 8, 0)
    lane = np.where(i < 0, -1, np.where(i < laned_end, i % 8, 8))
    return key, lane, np.searchsorted(group, np.arange(len(key) + 1))


# --------------------------------------------------------------------------------------------------
# instances
# --------------------------------------------------------------------------------------------------
def fleet_instance(seed, *, n_robots=4, n_waypoints=9, n_poi=40):
    """Closed random paths (one with a repeated waypoint: a zero-length segment), points of interest
    near them and some far, and fields that nearly agree (bases shared) next to ones that do not."""
    rng = np.random.default_rng(seed)
    paths = []
    for r in range(n_robots):
        ang = np.sort(rng.uniform(0.0, 2 * np.pi, n_waypoints))
        radius = rng.uniform(0.1, 0.3, n_waypoints)
        paths.append(rng.uniform(0.3, 0.7, 2) + radius[:, None] * np.column_stack([np.cos(ang), np.sin(ang)]))
    paths[0][3] = paths[0][2]
    pool = np.concatenate(paths)
    poi = np.vstack([pool[rng.choice(len(pool), n_poi - 5, replace=False)] + rng.normal(scale=0.06, size=(n_poi - 5, 2)),
                     rng.uniform(0, 1, (5, 2))])
    phi = rng.uniform(0.2, 1.0, n_poi)
    phi[rng.choice(n_poi, 6, replace=False)] = 0.0  # free rows
    phis = np.vstack([phi * (1.0 + 1e-4 * rng.standard_normal(n_poi)) for _ in range(n_robots)]
                     + [phi * rng.uniform(0.5, 2.0, n_poi), phi])
    return paths, poi, phis


def run_calls(monkeypatch, name, check, *, seeds=range(4), calls=3):
    """Solve a few fleet instances (each over ``calls`` moves of its paths) with SpeedLP.``name``
    (or the module function ``name``) wrapped by ``check(original, *args)``; returns how many calls
    it saw."""
    seen = []
    owner = SpeedLP if hasattr(SpeedLP, name) else speed_lp
    original = getattr(owner, name)

    def wrapped(*args, **kwargs):
        seen.append(1)
        return check(original, *args, **kwargs)

    monkeypatch.setattr(owner, name, wrapped)
    for seed in seeds:
        paths, poi, phis = fleet_instance(seed)
        lp = SpeedLP(**KW)
        for call in range(calls):
            lp.solve_fields([p + 2e-3 * call for p in paths], poi, phis, gradients=[True] * (len(phis) - 1) + [False])
    return len(seen)


@contextlib.contextmanager
def _no_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


def same(a, b):
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


# --------------------------------------------------------------------------------------------------
# tests
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(6))
def test_compiled_chord_gradients_have_the_bits_of_the_numpy_formulation(seed):
    starts, ends, points, rho = chord_case(seed, tangents=(1.0, 1 - 1e-6))
    geo = _chord_geometry(starts, ends, points, rho)
    for floor in (1e-2, 0.3):
        # every pair (covered or not), and the covered ones as the LP asks for them
        for point, seg in (np.nonzero(np.ones_like(geo.chord, dtype=bool)), geo.covered):
            got = speed_lp._chord_gradients(geo, point, seg, rho, floor)
            want = plain_chord_gradients(geo, point, seg, rho, floor)
            assert all(same(g, w) for g, w in zip(got, want))
    assert (geo.chord > 0).sum() > 20


def test_compiled_margin_gradients_have_the_bits_of_the_numpy_formulation(monkeypatch):
    def check(original, self, prob, geo, c_seg, y, row_dual, terms=None):
        got = original(self, prob, geo, c_seg, y, row_dual, terms)
        terms = self._gradient_terms(prob, geo, row_dual) if terms is None else terms
        assert same(got, plain_margin_gradients(prob, geo, c_seg, y, row_dual, terms))
        return got

    assert run_calls(monkeypatch, "_margin_gradients", check) >= 12


def test_compiled_speeds_have_the_bits_of_the_numpy_formulation(monkeypatch):
    def check(original, self, prob, geo, values):
        got = original(self, prob, geo, values)
        assert all(same(g, w) for g, w in zip(got, plain_speeds(self, prob, geo, values)))
        return got

    assert run_calls(monkeypatch, "_speeds", check) == 12
    # and on y at and beyond the speed bounds, NaN included
    paths, poi, _ = fleet_instance(0)
    prob = _problem(paths, poi)
    geo = _chord_geometry(prob.starts, prob.ends, prob.poi, KW["rho"])
    lp = SpeedLP(**KW)
    rng = np.random.default_rng(1)
    n_seg, n_rob = prob.starts.shape[0], len(prob.sizes)
    values = rng.uniform(0.0, 3.0, (5, n_seg + n_rob + 1)) * rng.choice([0.0, 1e-3, 1.0, 1e3], (5, n_seg + n_rob + 1))
    values[1, 4] = np.nan
    values[2, n_seg + 1] = np.nan
    with np.errstate(divide="ignore", invalid="ignore"):
        got, want = lp._speeds(prob, geo, values), plain_speeds(lp, prob, geo, values)
    assert all(same(g, w) for g, w in zip(got, want))


def test_compiled_degeneracy_has_the_bits_of_the_numpy_formulation(monkeypatch):
    def check(original, values, duals, lower, upper, cover_lower, n_col, tol):
        got = original(values, duals, lower, upper, cover_lower, n_col, tol)
        full_lower = np.tile(lower, (len(values), 1))
        full_lower[:, n_col : n_col + cover_lower.shape[1]] = cover_lower
        assert same(got, plain_is_degenerate(values, duals, full_lower, upper, n_col, tol))
        return got

    assert run_calls(monkeypatch, "_degenerate_vertices", check) == 12


def test_compiled_basis_layout_has_the_bits_of_the_numpy_formulation(monkeypatch):
    checked = []

    def check(original, basic, cover_lower, n_col, lower, upper, tol):
        got = original(basic, cover_lower, n_col, lower, upper, tol)
        want = plain_basis_layout(basic, cover_lower, n_col, (lower, upper), tol)
        assert all(same(g, w) for g, w in zip(got, want))
        checked.append(len(got[3]))
        return got

    assert run_calls(monkeypatch, "_basis_layout", check) >= 12
    assert max(checked) > 0  # some bases hold coverage rows at their bound


def test_compiled_basis_reuse_has_the_bits_of_the_numpy_formulation(monkeypatch):
    outcomes = []

    def check(original, self, prob, vertex, cover_lower):
        want = plain_from_basis(self, vertex, cover_lower)
        got = original(self, prob, vertex, cover_lower)
        assert (got is None) == (want is None) and (got is None or same(got, want))
        outcomes.append(got is None)
        return got

    assert run_calls(monkeypatch, "_from_basis", check, seeds=range(6)) >= 60
    assert 0 < sum(outcomes) < len(outcomes)  # the bases served some fields and not others


def test_a_highs_scheduler_started_with_another_thread_count_is_joined_not_failed():
    # SpeedLP runs HiGHS with threads = 1; HiGHS's scheduler (one per thread) refuses a run whose
    # count differs from the one it started with. In a thread where another instance started it
    # with 2, the LP still solves (it takes the default), with the same answer.
    import threading

    paths, poi, phis = fleet_instance(0)
    here = SpeedLP(**KW).solve(paths, poi, phis[0])
    out = {}

    def elsewhere():
        other = speed_lp._new_highs()
        other.setOptionValue("threads", 2)
        other.passModel(1, 1, 1, int(speed_lp.highspy.MatrixFormat.kColwise), int(speed_lp.highspy.ObjSense.kMaximize),
                        0.0, np.ones(1), np.zeros(1), np.ones(1), np.full(1, -np.inf), np.ones(1),
                        np.array([0, 1], dtype=np.int32), np.zeros(1, dtype=np.int32), np.ones(1),
                        np.zeros(1, dtype=np.int32))  # fmt: skip
        assert other.run() == speed_lp.highspy.HighsStatus.kOk
        lp = SpeedLP(**KW)
        with _no_warning():
            out["profile"] = lp.solve(paths, poi, phis[0])
        out["threads"] = lp._highs.getOptionValue("threads")[1]

    worker = threading.Thread(target=elsewhere)
    worker.start()
    worker.join()
    there = out["profile"]
    assert there.ok and out["threads"] == 0
    assert there.margin == here.margin
    assert all(same(a, b) for a, b in zip(there.inverse_speeds + there.margin_gradients,
                                          here.inverse_speeds + here.margin_gradients))


def test_compiled_matrix_has_the_layout_and_bits_of_the_numpy_assembly(monkeypatch):
    def check(original, self, prob, geo, sums, c_seg):
        got = original(self, prob, geo, sums, c_seg)
        want = plain_matrix(self, prob, geo, sums, c_seg)
        assert got[0] == want[0] and all(same(g, w) for g, w in zip(got[1:], want[1:]))
        return got

    assert run_calls(monkeypatch, "_matrix", check) == 12


@pytest.mark.parametrize("sizes", [(3, 5, 7), (8, 9, 12), (20, 20, 20), (17, 44, 129), (1, 2)])
def test_compiled_block_layout_is_the_numpy_one(sizes):
    rng = np.random.default_rng(sum(sizes))
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    chord = np.where(rng.uniform(size=(30, int(offsets[-1]))) < 0.2, rng.uniform(size=(30, int(offsets[-1]))), 0.0)
    chord[0] = rng.uniform(0.5, 1.0, chord.shape[1])  # a point every segment covers
    chord[1] = 0.0  # and one none does
    point, seg = np.nonzero(chord)
    got = speed_lp._block_layout(point, seg, offsets)
    assert all(same(g, w) for g, w in zip(got, plain_block_layout(point, seg, offsets, sizes)))
