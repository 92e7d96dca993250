"""Tests of mjtestbed.planning.speed_lp against hand-solved LPs, dense sampling, finite differences and an
independent scipy.optimize.linprog formulation of the same LP."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.optimize import linprog

from mjtestbed.bench.planning import benchmark_speed_lp
from mjtestbed.planning.speed_lp import (
    DEFAULT_HALF_CHORD_FLOOR,
    SpeedLP,
    SpeedLPStatus,
    chord_length_gradients,
    chord_lengths,
    solve_speed_lp,
)

SQUARE = np.array([[0.2, 0.2], [0.8, 0.2], [0.8, 0.8], [0.2, 0.8]])  # side 0.6, counter-clockwise


# --------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------
def sampled_chords(starts, ends, points, rho, k=4001):
    """(m, S) length inside each disc by sampling each segment at k midpoints."""
    u = (np.arange(k) + 0.5) / k
    pts = starts[None, :, None, :] + u[None, None, :, None] * (ends - starts)[None, :, None, :]
    inside = np.linalg.norm(pts - points[:, None, None, :], axis=-1) < rho  # a tangent point has measure 0
    return inside.mean(axis=-1) * np.linalg.norm(ends - starts, axis=1)[None, :]


def segments(waypoints):
    starts = np.concatenate(waypoints)
    ends = np.concatenate([np.roll(w, -1, axis=0) for w in waypoints])
    return starts, ends


def kink_distances(starts, ends, points, rho):
    """(m, S) distance (in arc length or offset) of each (point, segment) pair from a chord kink:
    tangency, or an end of the segment crossing the circle."""
    d = ends - starts
    n = np.linalg.norm(d, axis=1)
    e = d / n[:, None]
    f = points[:, None, :] - starts[None, :, :]
    s0 = np.einsum("msd,sd->ms", f, e)
    h = e[:, 0] * f[..., 1] - e[:, 1] * f[..., 0]
    out = np.abs(np.abs(h) - rho)
    cuts = np.abs(h) < rho
    w = np.sqrt(np.where(cuts, rho**2 - h**2, 0.0))
    for edge in (s0 - w, s0 + w):
        for at in (0.0, n):
            out = np.where(cuts, np.minimum(out, np.abs(edge - at)), out)
    return out


def random_instance(seed, *, n_robots=2, n_waypoints=6, n_poi=5):
    """Star-shaped random closed paths with points of interest scattered near their waypoints."""
    rng = np.random.default_rng(seed)
    paths = []
    for _ in range(n_robots):
        ang = np.sort(rng.uniform(0.0, 2 * np.pi, n_waypoints))
        radius = rng.uniform(0.15, 0.3, n_waypoints)
        paths.append(rng.uniform(0.3, 0.7, 2) + radius[:, None] * np.column_stack([np.cos(ang), np.sin(ang)]))
    pool = np.concatenate(paths)
    poi = pool[rng.choice(len(pool), n_poi, replace=False)] + rng.normal(scale=0.05, size=(n_poi, 2))
    phi = rng.uniform(0.2, 1.0, n_poi)
    return paths, poi, phi


KW = dict(rho=0.12, consumption_rate=10.0, v_min=0.1, v_max=1.0)


# --------------------------------------------------------------------------------------------------
# chord lengths
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "start, end, point, expected",
    [
        ((0.0, 0.0), (1.0, 0.0), (0.5, 0.1), 0.0),  # tangent: touches the circle only
        ((0.0, 0.0), (1.0, 0.0), (0.5, 0.3), 0.0),  # miss
        ((0.45, 0.0), (0.55, 0.02), (0.5, 0.0), np.hypot(0.1, 0.02)),  # fully inside
        ((0.5, 0.0), (1.0, 0.0), (0.5, 0.0), 0.1),  # start inside (at the centre)
        ((0.0, 0.0), (0.55, 0.0), (0.5, 0.0), 0.15),  # end inside
        ((0.0, 0.06), (1.0, 0.06), (0.5, 0.0), 2 * 0.08),  # passes through: 2 sqrt(0.1^2 - 0.06^2)
        ((0.0, 0.0), (0.3, 0.0), (0.5, 0.0), 0.0),  # line cuts the disc, the segment stops short
        ((0.5, 0.0), (0.5, 0.0), (0.5, 0.0), 0.0),  # zero-length segment
    ],
)
def test_chord_length_named_cases(start, end, point, expected):
    got = chord_lengths(np.array([start]), np.array([end]), np.array([point]), 0.1)
    assert got.shape == (1, 1)
    assert got[0, 0] == pytest.approx(expected, abs=1e-12)
    length = np.linalg.norm(np.subtract(end, start))
    if length > 0:
        sampled = sampled_chords(np.array([start], float), np.array([end], float), np.array([point], float), 0.1)
        assert got[0, 0] == pytest.approx(sampled[0, 0], abs=2 * length / 4001)  # a spacing per crossing


def test_chord_lengths_match_dense_sampling():
    rng = np.random.default_rng(0)
    starts = rng.uniform(0, 1, (30, 2))
    ends = starts + rng.normal(scale=0.15, size=(30, 2))
    points = rng.uniform(0, 1, (20, 2))
    got = chord_lengths(starts, ends, points, 0.12)
    want = sampled_chords(starts, ends, points, 0.12)
    assert (got > 0).sum() > 20  # the random set does exercise covered pairs
    # Sampling error: at most one sample spacing per crossing of the circle.
    assert np.abs(got - want).max() <= 2 * np.linalg.norm(ends - starts, axis=1).max() / 4001 + 1e-12


def test_chord_gradients_match_finite_differences():
    rng = np.random.default_rng(1)
    starts = rng.uniform(0.2, 0.8, (60, 2))
    ends = starts + rng.normal(scale=0.15, size=(60, 2))
    points = starts[:20] + 0.5 * (ends - starts)[:20] * rng.uniform(0, 1, (20, 1)) + rng.uniform(-0.1, 0.1, (20, 2))
    rho, h = 0.1, 1e-6
    d_start, d_end = chord_length_gradients(starts, ends, points, rho)
    smooth = kink_distances(starts, ends, points, rho) > 1e-4  # kinks have one-sided derivatives
    # Each chord depends only on its own segment, so shifting every segment at once gives the
    # central difference of every (point, segment) pair.
    for grad, moving_start in ((d_start, True), (d_end, False)):
        for k in range(2):
            step = np.zeros_like(starts)
            step[:, k] = h
            if moving_start:
                plus, minus = (starts + step, ends), (starts - step, ends)
            else:
                plus, minus = (starts, ends + step), (starts, ends - step)
            fd = (chord_lengths(*plus, points, rho) - chord_lengths(*minus, points, rho)) / (2 * h)
            np.testing.assert_allclose(grad[..., k][smooth], fd[smooth], atol=1e-6)
    covered = chord_lengths(starts, ends, points, rho) > 0
    assert (covered & smooth).sum() >= 30  # enough covered pairs were differentiated
    assert np.all(d_start[~covered] == 0) and np.all(d_end[~covered] == 0)


def test_chord_gradient_covers_every_case_by_hand():
    # Horizontal segment a=(0,0) -> b=(1,0); disc centre q = (x, y).
    a, b = np.array([[0.0, 0.0]]), np.array([[1.0, 0.0]])
    rho = 0.1
    # Through: l = 2 sqrt(rho^2 - y^2); moving both ends up by delta is moving q down: dl = 2y/w.
    q = np.array([[0.5, 0.06]])
    ds, de = chord_length_gradients(a, b, q, rho)
    w = np.sqrt(rho**2 - 0.06**2)
    np.testing.assert_allclose((ds + de)[0, 0], [0.0, 2 * 0.06 / w], atol=1e-12)
    # Both ends inside: l = |b - a|.
    ds, de = chord_length_gradients(np.array([[0.0, 0.0]]), np.array([[0.05, 0.0]]), np.array([[0.02, 0.0]]), rho)
    np.testing.assert_allclose(ds[0, 0], [-1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(de[0, 0], [1.0, 0.0], atol=1e-12)


def test_chord_gradient_is_capped_at_tangency():
    a, b = np.array([[0.0, 0.0]]), np.array([[1.0, 0.0]])
    rho = 0.1
    # Exactly tangent: l = 0 and the one-sided derivative from the miss side, 0.
    ds, de = chord_length_gradients(a, b, np.array([[0.5, rho]]), rho)
    assert np.all(ds == 0) and np.all(de == 0)
    # Just inside: the true |dl/dy| = 2y/w is ~1e5; the cap floors w at floor * rho.
    y = rho * (1 - 1e-10)
    ds, de = chord_length_gradients(a, b, np.array([[0.5, y]]), rho)
    total = (ds + de)[0, 0, 1]
    assert np.isfinite(total)
    assert total == pytest.approx(2 * y / (DEFAULT_HALF_CHORD_FLOOR * rho), rel=1e-9)
    # A custom floor moves the cap.
    ds, de = chord_length_gradients(a, b, np.array([[0.5, y]]), rho, half_chord_floor=0.1)
    assert (ds + de)[0, 0, 1] == pytest.approx(2 * y / (0.1 * rho), rel=1e-9)


# --------------------------------------------------------------------------------------------------
# the LP on instances solvable by hand
# --------------------------------------------------------------------------------------------------
def test_square_with_point_at_centre_any_speed_is_optimal():
    # Every side has the same covered fraction, so tau/T = sum l / perimeter whatever the speeds.
    rho, c, phi = 0.35, 10.0, 2.0
    half = np.sqrt(rho**2 - 0.3**2)
    expected = c * 4 * 2 * half / 2.4 - phi
    for v_min, v_max in ((0.1, 1.0), (0.5, 0.6)):
        kw = dict(rho=rho, consumption_rate=c, v_min=v_min, v_max=v_max)
        prof = solve_speed_lp([SQUARE], np.array([[0.5, 0.5]]), np.array([phi]), **kw)
        assert prof.status == SpeedLPStatus.OPTIMAL
        assert prof.margin == pytest.approx(expected, rel=1e-12)
        # Every speed profile is optimal (dual degenerate): S has a kink here (shifting the square
        # up gives the bottom side more chord and the top less, and the LP favours whichever
        # gains), so the gradient is one-sided and the profile says so.
        assert prof.degenerate
        # Of the equally good profiles the shortest period is reported: the fastest side at v_max.
        assert prof.speeds(0).max() == pytest.approx(v_max, rel=1e-12)


def test_square_with_point_at_corner_goes_slow_while_covering():
    # q at waypoint 0: segments 0 (start inside) and 3 (end inside) each cover rho. Optimum: v_min on
    # them, v_max on 1 and 2; tau = 2 rho / v_min, T = 1.2 / v_min + 1.2 / v_max.
    rho, c, phi, v_min, v_max = 0.1, 10.0, 0.5, 0.1, 1.0
    kw = dict(rho=rho, consumption_rate=c, v_min=v_min, v_max=v_max)
    prof = solve_speed_lp([SQUARE], np.array([[0.2, 0.2]]), np.array([phi]), **kw)
    tau, period = 2 * rho / v_min, 1.2 / v_min + 1.2 / v_max
    assert prof.margin == pytest.approx(c * tau / period - phi, rel=1e-12)
    np.testing.assert_allclose(prof.speeds(0), [v_min, v_max, v_max, v_min], rtol=1e-12)
    np.testing.assert_allclose(prof.periods, [period], rtol=1e-12)
    np.testing.assert_allclose(prof.coverage_times, [[tau]], rtol=1e-12)
    assert list(prof.critical_points) == [0] and not prof.degenerate
    # Gradient by hand. Moving waypoint 0 by +dx shortens segment 0 and its covered part by dx
    # (segment 3 changes only to second order): d tau = d T = -alpha_0 dx, so
    # dS/dx = -c alpha_0 (T - tau) / T^2; by symmetry the same in y. Moving waypoint 1 by +dx
    # lengthens segment 0 only: dS/dx = -c tau alpha_0 / T^2; by +dy it shortens segment 1:
    # dS/dy = +c tau alpha_1 / T^2.
    a0, a1 = 1 / v_min, 1 / v_max
    g = prof.margin_gradients[0]
    np.testing.assert_allclose(g[0], [-c * a0 * (period - tau) / period**2] * 2, rtol=1e-9)
    np.testing.assert_allclose(g[1], [-c * tau * a0 / period**2, c * tau * a1 / period**2], rtol=1e-9)


@pytest.mark.parametrize("v_min, v_max", [(0.1, 1.0), (0.5, 0.6)])
def test_two_corners_trade_off(v_min, v_max):
    # Corners A = waypoint 0 (segments 0, 3) and C = waypoint 2 (segments 1, 2), 0.1 covered on each
    # segment. With x the share of the period spent on A's segments, S = min(c x/6 - phi_A,
    # c (1 - x)/6 - phi_C); x is free in [v_min, v_max] / (v_min + v_max). Interior optimum
    # x* = 1/2 + 3 (phi_A - phi_C)/c, where S = c/12 - (phi_A + phi_C)/2; else clamped.
    c, phi_a, phi_c = 10.0, 0.5, 0.2
    x = np.clip(0.5 + 3 * (phi_a - phi_c) / c, v_min / (v_min + v_max), v_max / (v_min + v_max))
    expected = min(c * x / 6 - phi_a, c * (1 - x) / 6 - phi_c)
    prof = solve_speed_lp(
        [SQUARE], np.array([[0.2, 0.2], [0.8, 0.8]]), np.array([phi_a, phi_c]),
        rho=0.1, consumption_rate=c, v_min=v_min, v_max=v_max,
    )  # fmt: skip
    assert prof.margin == pytest.approx(expected, rel=1e-12)
    alpha = prof.inverse_speeds[0]
    assert (alpha[0] + alpha[3]) / alpha.sum() == pytest.approx(x, rel=1e-9)
    if v_min == 0.1:
        assert expected == pytest.approx(c / 12 - (phi_a + phi_c) / 2)  # the interior case
        assert set(prof.critical_points) == {0, 1}
    else:
        assert list(prof.critical_points) == [0]  # clamped by the speed ratio: only A binds


def test_two_robots_sharing_a_point_add_up_with_per_robot_rates():
    # Robot 1 flies SQUARE, robot 2 a square of side 0.3 with the same corner (0.2, 0.2).
    # Each robot's best share is rho / (side (1 + v_min/v_max)); S = c1 share1 + c2 share2 - phi.
    small = np.array([[0.2, 0.2], [0.2, 0.5], [0.5, 0.5], [0.5, 0.2]])
    rho, v_min, v_max, phi = 0.1, 0.1, 1.0, 3.0
    c = np.array([10.0, 4.0])
    share = [rho / (side * (1 + v_min / v_max)) for side in (0.6, 0.3)]
    kw = dict(rho=rho, consumption_rate=c, v_min=v_min, v_max=v_max)
    prof = solve_speed_lp([SQUARE, small], np.array([[0.2, 0.2]]), np.array([phi]), **kw)
    assert prof.margin == pytest.approx(c @ share - phi, rel=1e-12)
    assert prof.periods.shape == (2,) and prof.coverage_times.shape == (2, 1)
    np.testing.assert_allclose(prof.coverage_times[:, 0] / prof.periods, share, rtol=1e-12)


def test_unreachable_point_pins_the_margin():
    # Two points no path passes within rho of: S = -max phi over them, whatever the speeds.
    poi = np.array([[0.2, 0.2], [0.5, 0.5], [0.95, 0.05]])
    phi = np.array([0.5, 0.7, 0.4])
    for v_min, v_max in ((0.1, 1.0), (0.3, 2.0)):
        prof = solve_speed_lp([SQUARE], poi, phi, rho=0.1, consumption_rate=10.0, v_min=v_min, v_max=v_max)
        assert prof.status == SpeedLPStatus.OPTIMAL
        assert prof.margin == pytest.approx(-0.7, abs=1e-12)
        assert list(prof.critical_points) == [1]
        np.testing.assert_allclose(prof.coverage_times[0, 1:], 0.0)
        np.testing.assert_allclose(prof.margin_gradients[0], 0.0, atol=1e-12)  # S is flat in p here


def test_points_with_zero_rate_are_not_constraints():
    # An uncovered point with phi = 0 (or < 0) is no point of interest and must not pin S at 0.
    poi = np.array([[0.2, 0.2], [0.5, 0.5], [0.9, 0.9]])
    with_zero = solve_speed_lp([SQUARE], poi, np.array([0.5, 0.0, -1.0]), **{**KW, "rho": 0.1})
    alone = solve_speed_lp([SQUARE], poi[:1], np.array([0.5]), **{**KW, "rho": 0.1})
    assert with_zero.margin == pytest.approx(alone.margin, rel=1e-12) and alone.margin > 0
    assert with_zero.coverage_times.shape == (1, 3)


def test_repeated_waypoint_changes_nothing():
    # A zero-length segment carries no time: the margin is that of the path without the repeat.
    poi = np.array([[0.2, 0.2], [0.8, 0.8]])
    phi = np.array([0.5, 0.2])
    repeated = np.insert(SQUARE, 1, SQUARE[1], axis=0)
    a = solve_speed_lp([SQUARE], poi, phi, **{**KW, "rho": 0.1})
    b = solve_speed_lp([repeated], poi, phi, **{**KW, "rho": 0.1})
    assert b.margin == pytest.approx(a.margin, rel=1e-12)
    assert b.periods[0] == pytest.approx(a.periods[0], rel=1e-12)
    assert np.all(np.isfinite(b.margin_gradients[0]))
    assert np.all(np.isnan(solve_speed_lp([SQUARE], poi, phi, **KW, gradients=False).margin_gradients[0]))


def test_no_points_of_interest():
    prof = solve_speed_lp([SQUARE], np.array([[0.5, 0.5]]), np.array([0.0]), **KW)
    assert prof.status == SpeedLPStatus.NO_POINTS_OF_INTEREST and prof.ok
    assert prof.margin == np.inf
    np.testing.assert_allclose(prof.speeds(0), KW["v_max"])
    np.testing.assert_allclose(prof.periods, [2.4 / KW["v_max"]])


# --------------------------------------------------------------------------------------------------
# the LP against independent references
# --------------------------------------------------------------------------------------------------
def linprog_margin(paths, poi, phi, *, rho, consumption_rate, v_min, v_max):
    """The DESIGN.md LP in (y, t, s), written out independently for scipy's interior-point HiGHS."""
    starts, ends = segments(paths)
    n_seg, n_rob = starts.shape[0], len(paths)
    robot = np.repeat(np.arange(n_rob), [len(p) for p in paths])
    c = np.broadcast_to(consumption_rate, (n_rob,))[robot]
    lengths = np.linalg.norm(ends - starts, axis=1)
    keep = phi > 0
    cover = chord_lengths(starts, ends, poi[keep], rho) * c
    n_var = n_seg + n_rob + 1
    rows, rhs = [], []
    for k in range(cover.shape[0]):  # -(c l . y) + s <= -phi
        row = np.zeros(n_var)
        row[:n_seg], row[-1] = -cover[k], 1.0
        rows.append(row), rhs.append(-phi[keep][k])
    for j in range(n_seg):  # y - t/v_min <= 0 and t/v_max - y <= 0
        for sign, v in ((1.0, v_min), (-1.0, v_max)):
            row = np.zeros(n_var)
            row[j], row[n_seg + robot[j]] = sign, -sign / v
            rows.append(row), rhs.append(0.0)
    a_eq = np.zeros((n_rob, n_var))
    a_eq[robot, np.arange(n_seg)] = lengths
    cost = np.zeros(n_var)
    cost[-1] = -1.0
    bounds = [(0, None)] * (n_seg + n_rob) + [(None, None)]
    res = linprog(cost, A_ub=np.array(rows), b_ub=rhs, A_eq=a_eq, b_eq=np.ones(n_rob), bounds=bounds,
                  method="highs-ipm")  # interior point: another algorithm than the module's simplex
    assert res.status == 0, res.message
    return -res.fun


@pytest.mark.parametrize("seed", range(6))
def test_linprog_reference_agrees(seed):
    paths, poi, phi = random_instance(seed, n_robots=1 + seed % 3, n_waypoints=5 + seed, n_poi=4 + seed)
    if seed == 5:
        poi[0] = [0.02, 0.98]  # an unreachable point too
    kw = {**KW, "consumption_rate": np.linspace(8.0, 12.0, len(paths))}
    prof = solve_speed_lp(paths, poi, phi, **kw)
    assert prof.margin == pytest.approx(linprog_margin(paths, poi, phi, **kw), abs=1e-7)
    # The speeds returned are feasible and do achieve the margin reported.
    starts, ends = segments(paths)
    l = chord_lengths(starts, ends, poi, KW["rho"])
    for r, alpha in enumerate(prof.inverse_speeds):
        assert np.all(alpha >= 1 / KW["v_max"] - 1e-12) and np.all(alpha <= 1 / KW["v_min"] + 1e-12)
        assert prof.speeds(r).max() == pytest.approx(KW["v_max"], rel=1e-12)  # the shortest period
    alpha = np.concatenate(prof.inverse_speeds)
    lengths = np.linalg.norm(ends - starts, axis=1)
    robot = np.repeat(np.arange(len(paths)), [len(p) for p in paths])
    period = np.bincount(robot, alpha * lengths)
    tau = np.stack([np.bincount(robot, alpha * l[q], minlength=len(paths)) for q in range(len(poi))], axis=1)
    np.testing.assert_allclose(prof.periods, period, rtol=1e-12)
    np.testing.assert_allclose(prof.coverage_times, tau, rtol=1e-12, atol=1e-15)
    margin = np.min((kw["consumption_rate"] @ (tau / period[:, None]) - phi)[phi > 0])
    assert prof.margin == pytest.approx(margin, rel=1e-12)


def central_differences(paths, margin_of, h):
    """dS/dp of every waypoint coordinate by central differences: margin_of(paths) -> S, each waypoint
    of each path moved by +-h in x and in y. A list of (n_r, 2) arrays like SpeedProfile.margin_gradients."""
    gradients = []
    for r, path in enumerate(paths):
        fd = np.zeros_like(path)
        for i in range(len(path)):
            for k in range(2):
                moved = []
                for step in (h, -h):
                    shifted = [p.copy() for p in paths]
                    shifted[r][i, k] += step
                    moved.append(margin_of(shifted))
                fd[i, k] = (moved[0] - moved[1]) / (2 * h)
        gradients.append(fd)
    return gradients


def test_margin_gradient_matches_central_differences():
    # Random instances; S is differentiable where the optimal basis is neither primal nor dual
    # degenerate and no chord sits at a kink. Others are skipped (not loosened) and counted.
    h = 1e-6
    tested = 0
    for seed in range(30):
        paths, poi, phi = random_instance(100 + seed)
        lp = SpeedLP(**KW)
        prof = lp.solve(paths, poi, phi)
        starts, ends = segments(paths)
        if prof.degenerate or kink_distances(starts, ends, poi, KW["rho"]).min() < 1e-4:
            continue
        scale = max(1.0, max(np.abs(g).max() for g in prof.margin_gradients))
        fd = central_differences(paths, lambda moved: lp.solve(moved, poi, phi, gradients=False).margin, h)
        for r in range(len(paths)):
            np.testing.assert_allclose(prof.margin_gradients[r], fd[r], rtol=1e-6, atol=1e-6 * scale)
        tested += 1
        if tested == 5:
            break
    assert tested == 5, f"only {tested} non-degenerate instances among the seeds"


def test_coverage_times_match_flying_the_path():
    # Fly robot 0 along its path at the LP speeds in small time steps and clock the time inside
    # each footprint: an independent check of tau_r(q) and T_r.
    paths, poi, phi = random_instance(3)
    prof = solve_speed_lp(paths, poi, phi, **KW)
    path, speeds = paths[0], prof.speeds(0)
    dt = 1e-4
    inside = np.zeros(len(poi))
    clock = 0.0
    for j in range(len(path)):
        a, b = path[j], path[(j + 1) % len(path)]
        duration = np.linalg.norm(b - a) / speeds[j]
        t = (np.arange(int(np.ceil(duration / dt))) + 0.5) * (duration / np.ceil(duration / dt))
        pos = a + (t / duration)[:, None] * (b - a)
        inside += (np.linalg.norm(pos[:, None, :] - poi[None], axis=-1) <= KW["rho"]).sum(axis=0) * (duration / len(t))
        clock += duration
    assert clock == pytest.approx(prof.periods[0], rel=1e-12)
    np.testing.assert_allclose(prof.coverage_times[0], inside, atol=2 * dt)


def test_warm_start_gives_the_cold_answer_in_fewer_iterations():
    rng = np.random.default_rng(7)
    paths, poi, phi = random_instance(11, n_waypoints=12, n_poi=12)
    warm = SpeedLP(**KW)
    warm.solve(paths, poi, phi)
    no_warm = SpeedLP(**KW, warm_start=False)
    no_warm.solve(paths, poi, phi)
    warm_iters = cold_iters = 0
    for _ in range(8):
        paths = [p + rng.normal(scale=1e-3, size=p.shape) for p in paths]
        phi = phi * rng.uniform(0.99, 1.01, phi.shape)
        a = warm.solve(paths, poi, phi)
        b = solve_speed_lp(paths, poi, phi, **KW)
        assert no_warm.solve(paths, poi, phi).simplex_iterations == b.simplex_iterations  # really cold
        assert a.margin == pytest.approx(b.margin, rel=1e-10, abs=1e-12)
        if not (a.degenerate or b.degenerate):
            for ga, gb in zip(a.margin_gradients, b.margin_gradients):
                np.testing.assert_allclose(ga, gb, rtol=1e-8, atol=1e-10)
        warm_iters += a.simplex_iterations
        cold_iters += b.simplex_iterations
    assert warm_iters < cold_iters / 2


def test_solve_fields_matches_separate_solves_and_keeps_a_basis_per_field():
    paths, poi, phi = random_instance(4, n_waypoints=10, n_poi=10)
    phis = np.vstack([phi, phi * np.linspace(0.5, 1.5, len(phi)), np.zeros_like(phi), phi[::-1]])
    lp = SpeedLP(**KW)
    for call in range(2):
        fields = phis * (1.0 + 1e-9 * call)  # not the same inputs twice: that would be answered from the cache
        out = lp.solve_fields(paths, poi, fields)
        assert len(out) == len(phis)
        for prof, field in zip(out, fields):
            ref = solve_speed_lp(paths, poi, field, **KW)
            assert prof.status == ref.status
            assert prof.margin == pytest.approx(ref.margin, rel=1e-10)
            if call == 1 and prof.status == SpeedLPStatus.OPTIMAL:
                assert prof.simplex_iterations == 0  # restarted from this field's own optimal basis
    assert out[2].status == SpeedLPStatus.NO_POINTS_OF_INTEREST
    with pytest.raises(ValueError, match="phis"):
        lp.solve_fields(paths, poi, phi)


# --------------------------------------------------------------------------------------------------
# one basis for several fields (solve_fields with share_bases, the default)
# --------------------------------------------------------------------------------------------------
def disjoint_instance(seed, *, n_waypoints=7, n_poi=8):
    """Two small closed paths in the left and right halves of Q, each point of interest near one of
    them only: no point is covered by both robots, so the LP falls apart into one block per robot."""
    rng = np.random.default_rng(seed)
    paths = []
    for centre in ((0.25, 0.5), (0.75, 0.5)):
        ang = np.sort(rng.uniform(0.0, 2 * np.pi, n_waypoints))
        radius = rng.uniform(0.08, 0.16, n_waypoints)
        paths.append(np.array(centre) + radius[:, None] * np.column_stack([np.cos(ang), np.sin(ang)]))
    pool = np.concatenate(paths)
    poi = pool[rng.choice(len(pool), n_poi, replace=False)] + rng.normal(scale=0.03, size=(n_poi, 2))
    return paths, poi, rng.uniform(0.2, 1.0, n_poi)


def covered_by(paths, poi):
    """(N, m) whether robot r's path passes within rho of each point."""
    return np.stack([chord_lengths(*segments([p]), poi, KW["rho"]).sum(axis=1) > 0 for p in paths])


def nearby_fields(phi, seed, *, count=4, spread=1e-4):
    """The field and count - 1 others within ``spread`` (relative) of it: estimates after consensus."""
    rng = np.random.default_rng(seed)
    return np.vstack([phi] + [phi * (1.0 + spread * rng.standard_normal(phi.shape)) for _ in range(count - 1)])


@pytest.mark.parametrize("kind", ["shared points", "disjoint"])
def test_fields_served_by_one_basis_are_each_fields_own_optimum(kind):
    # Every field's answer against a cold whole-fleet solve of that field alone (another HiGHS
    # instance) and scipy's interior point: the optimum always, the speeds and dS/dp where the
    # optimum is unique (non-degenerate in both), whether or not the robots share points.
    shared = compared = 0
    for seed in range(12):
        if kind == "disjoint":
            paths, poi, phi = disjoint_instance(seed)
            assert not covered_by(paths, poi).all(axis=0).any()  # no point is covered by both robots
        else:
            paths, poi, phi = random_instance(200 + seed, n_waypoints=8, n_poi=8)
            if not covered_by(paths, poi).all(axis=0).any():
                continue
        phis = nearby_fields(phi, seed)
        out = SpeedLP(**KW).solve_fields(paths, poi, phis)
        for k, (prof, field) in enumerate(zip(out, phis)):
            ref = solve_speed_lp(paths, poi, field, **KW)
            assert prof.status == ref.status == SpeedLPStatus.OPTIMAL
            assert prof.margin == pytest.approx(ref.margin, rel=1e-10, abs=1e-10)
            assert prof.margin == pytest.approx(linprog_margin(paths, poi, field, **KW), abs=1e-7)
            for alpha in prof.inverse_speeds:  # within the speed bounds
                assert np.all(alpha >= 1 / KW["v_max"] - 1e-12) and np.all(alpha <= 1 / KW["v_min"] + 1e-12)
            shared += prof.basis_of != k
            if prof.basis_of != k and not (prof.degenerate or ref.degenerate):
                for r in range(len(paths)):
                    np.testing.assert_allclose(prof.speeds(r), ref.speeds(r), rtol=1e-9)
                scale = max(1.0, max(np.abs(g).max() for g in ref.margin_gradients))
                for g, g_ref in zip(prof.margin_gradients, ref.margin_gradients):
                    np.testing.assert_allclose(g, g_ref, rtol=1e-8, atol=1e-10 * scale)
                compared += 1
    assert shared >= 10, f"only {shared} fields were served by another field's basis"
    if kind == "shared points":  # a disjoint LP is dual degenerate: the slack robot's speeds are not unique
        assert compared >= 5, f"only {compared} shared, non-degenerate fields to compare"


def test_margin_gradient_of_a_shared_basis_matches_central_differences():
    h = 1e-6
    tested = 0
    for seed in range(40):
        paths, poi, phi = random_instance(300 + seed)
        phis = nearby_fields(phi, seed, count=2, spread=1e-3)
        prof = SpeedLP(**KW).solve_fields(paths, poi, phis)[1]
        starts, ends = segments(paths)
        if prof.basis_of != 0 or prof.degenerate or kink_distances(starts, ends, poi, KW["rho"]).min() < 1e-4:
            continue
        scale = max(1.0, max(np.abs(g).max() for g in prof.margin_gradients))
        field_margin = lambda moved: solve_speed_lp(moved, poi, phis[1], **KW, gradients=False).margin  # noqa: E731
        fd = central_differences(paths, field_margin, h)
        for r in range(len(paths)):
            np.testing.assert_allclose(prof.margin_gradients[r], fd[r], rtol=1e-6, atol=1e-6 * scale)
        tested += 1
        if tested == 4:
            break
    assert tested == 4, f"only {tested} shared, non-degenerate instances among the seeds"


def test_a_basis_serves_another_field_only_where_it_stays_optimal():
    paths, poi, phi = random_instance(4, n_waypoints=10, n_poi=10)
    far = phi * np.linspace(0.3, 3.0, len(phi))  # another field: another optimal basis
    lp = SpeedLP(**KW)
    out = lp.solve_fields(paths, poi, np.vstack([phi, far, far * (1 + 1e-6), phi]))
    # far's basis serves its near twin but not phi again: phi's basis is no longer the current one
    assert [p.basis_of for p in out] == [0, 1, 1, 3]
    for prof, field in zip(out, (phi, far, far * (1 + 1e-6), phi)):
        assert prof.margin == pytest.approx(solve_speed_lp(paths, poi, field, **KW).margin, rel=1e-10)
    # The field of the basis's own solve again: the same vertex, bit for bit.
    twin = lp.solve_fields(paths, poi, np.vstack([far, far]) * (1 + 1e-9))
    assert twin[1].basis_of == 0 and twin[1].simplex_iterations == 0
    assert twin[1].margin == twin[0].margin
    for a, b in zip(twin[0].inverse_speeds + twin[0].margin_gradients, twin[1].inverse_speeds + twin[1].margin_gradients):
        assert np.array_equal(a, b)
    # Without sharing every field runs its own simplex.
    assert [p.basis_of for p in SpeedLP(**KW, share_bases=False).solve_fields(paths, poi, np.vstack([phi, phi]))] == [0, 1]


def test_a_field_whose_points_differ_is_not_served_by_the_basis():
    # A point of interest of the first field that is no point of interest of the second (phi <= 0
    # there): the basis holds its row at phi, which the second field has no bound for.
    paths, poi, phi = random_instance(6, n_waypoints=10, n_poi=10)
    first = SpeedLP(**KW).solve(paths, poi, phi)
    held = first.critical_points[0]
    other = phi.copy()
    other[held] = 0.0
    out = SpeedLP(**KW).solve_fields(paths, poi, np.vstack([phi, other]))
    assert out[1].basis_of == 1
    assert out[1].margin == pytest.approx(solve_speed_lp(paths, poi, other, **KW).margin, rel=1e-10)
    # The other way round a free row gains a bound: the basis holds it basic, so it serves the new
    # field where the row's activity already meets it (a slack point) and not where it does not.
    ref = solve_speed_lp(paths, poi, phi, **KW)
    served = []
    for extra in range(len(phi)):
        fewer = phi.copy()
        fewer[extra] = 0.0
        out = SpeedLP(**KW).solve_fields(paths, poi, np.vstack([fewer, phi]))
        assert out[1].margin == pytest.approx(ref.margin, rel=1e-10)
        served.append(out[1].basis_of == 0)
        if served[-1]:  # the point was slack at the vertex of the field without it: the same optimum
            assert out[0].margin == pytest.approx(ref.margin, rel=1e-9)
    assert any(served) and not all(served)


def test_identical_inputs_are_answered_without_a_solve_and_any_change_solves_again():
    paths, poi, phi = random_instance(5, n_waypoints=10, n_poi=10)
    lp = SpeedLP(**KW)
    first = lp.solve(paths, poi, phi)
    assert lp.solve([p.copy() for p in paths], poi.copy(), phi.copy()) is first
    assert lp.solve(paths, poi, phi, gradients=False) is not first  # other outputs asked for
    moved = [p.copy() for p in paths]
    moved[1][3, 0] += 1e-12
    again = lp.solve(moved, poi, phi)
    assert again is not first and again.simplex_iterations == 0  # solved, from the optimal basis
    assert again.margin == pytest.approx(first.margin, abs=1e-9)
    assert lp.solve(paths, poi, phi * (1 + 1e-12)) is not first


def test_failed_solve_is_reported_not_hidden():
    lp = SpeedLP(**KW, iteration_limit=0)
    paths, poi, phi = random_instance(2)
    with pytest.warns(RuntimeWarning, match="speed LP not solved"):
        prof = lp.solve(paths, poi, phi)
    assert prof.status == SpeedLPStatus.FAILED and not prof.ok
    assert np.isnan(prof.margin)
    assert all(np.isnan(g).all() for g in prof.margin_gradients)
    np.testing.assert_allclose(prof.speeds(1), KW["v_max"])  # a flyable fallback


def test_failed_fields_are_not_answered_from_a_basis():
    lp = SpeedLP(**KW, iteration_limit=0)
    paths, poi, phi = random_instance(2)
    with pytest.warns(RuntimeWarning, match="speed LP not solved"):
        out = lp.solve_fields(paths, poi, np.vstack([phi, phi * 1.001]))
    assert [p.status for p in out] == [SpeedLPStatus.FAILED] * 2 and [p.basis_of for p in out] == [-1, -1]


def test_profile_is_immutable():
    prof = solve_speed_lp([SQUARE], np.array([[0.2, 0.2]]), np.array([0.5]), **KW)
    with pytest.raises(Exception):
        prof.margin = 0.0
    with pytest.raises(ValueError):
        prof.inverse_speeds[0][0] = 1.0
    with pytest.raises(ValueError, match="robot"):
        prof.speeds(1)


# --------------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------------
POI, PHI = np.array([[0.2, 0.2]]), np.array([0.5])


@pytest.mark.parametrize(
    "changes, name",
    [
        ({"v_min": 1.0, "v_max": 1.0}, "v_min"),
        ({"v_min": 2.0, "v_max": 1.0}, "v_min"),
        ({"v_min": 0.0}, "v_min"),
        ({"v_max": float("nan")}, "v_max"),
        ({"rho": -0.1}, "rho"),
        ({"rho": 0.0}, "rho"),
        ({"consumption_rate": 0.0}, "consumption_rate"),
        ({"consumption_rate": np.array([1.0, np.nan])}, "consumption_rate"),
        ({"consumption_rate": np.ones((2, 2))}, "consumption_rate"),
    ],
)
def test_bad_parameters_raise(changes, name):
    with pytest.raises(ValueError, match=name):
        SpeedLP(**{**KW, **changes})
    with pytest.raises(ValueError, match=name):
        solve_speed_lp([SQUARE], POI, PHI, **{**KW, **changes})


@pytest.mark.parametrize(
    "waypoints, poi, phi, name",
    [
        ([], POI, PHI, "waypoints"),
        ([np.zeros((4, 3))], POI, PHI, r"waypoints\[0\]"),
        ([SQUARE, np.where(SQUARE > 0.5, np.nan, SQUARE)], POI, PHI, r"waypoints\[1\]"),
        ([SQUARE[:1]], POI, PHI, r"waypoints\[0\]"),
        ([np.full((3, 2), 0.5)], POI, PHI, r"waypoints\[0\]"),  # a path of zero length
        ([SQUARE], np.zeros((1, 3)), PHI, "poi"),
        ([SQUARE], np.array([[np.inf, 0.2]]), PHI, "poi"),
        ([SQUARE], POI, np.array([0.5, 0.1]), "phi"),
        ([SQUARE], POI, np.array([np.nan]), "phi"),
    ],
)
def test_bad_inputs_raise(waypoints, poi, phi, name):
    with pytest.raises(ValueError, match=name):
        solve_speed_lp(waypoints, poi, phi, **KW)


def test_bad_chord_inputs_and_rate_count_raise():
    with pytest.raises(ValueError, match="ends"):
        chord_lengths(np.zeros((3, 2)), np.zeros((2, 2)), POI, 0.1)
    with pytest.raises(ValueError, match="rho"):
        chord_length_gradients(np.zeros((1, 2)), np.ones((1, 2)), POI, -1.0)
    with pytest.raises(ValueError, match="half_chord_floor"):
        chord_length_gradients(np.zeros((1, 2)), np.ones((1, 2)), POI, 0.1, half_chord_floor=0.0)
    with pytest.raises(ValueError, match="iteration_limit"):
        SpeedLP(**KW, iteration_limit=-1)
    with pytest.raises(ValueError, match="consumption_rate"):  # 3 rates for 1 robot
        solve_speed_lp([SQUARE], POI, PHI, **{**KW, "consumption_rate": np.ones(3)})


def test_benchmark_reports_its_figures():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no failed solve inside the benchmark
        out = benchmark_speed_lp(n_robots=2, n_waypoints=10, n_poi=12, repeats=2)
    for key in ("cold_ms", "warm_ms", "warm_nowarm_ms", "warm_with_gradients_ms", "gradient_ms", "chord_ms"):
        assert np.isfinite(out[key]) and out[key] > 0, key
    assert out["n_poi"] == 12


# --------------------------------------------------------------------------------------------------
# the fields post-processed together (bit-identity with the dense, one-field-at-a-time formulation)
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("sizes", [(3, 5, 7), (8, 9, 12), (20, 20, 20), (17, 44, 130), (129, 2)])
def test_sparse_coverage_times_have_the_bits_of_the_dense_reduction(sizes):
    # _CoverageSums follows numpy's pairwise reduction over the nonzero chords only: held to the
    # dense np.add.reduceat to the bit, on terms of wildly different magnitude (where any other
    # order of the additions rounds differently)
    from mjtestbed.planning.speed_lp import _CoverageSums

    rng = np.random.default_rng(sum(sizes))
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    m, n_seg = 40, int(offsets[-1])
    chord = np.where(rng.uniform(size=(m, n_seg)) < 0.3, 10.0 ** rng.uniform(-8, 2, (m, n_seg)), 0.0)
    chord[0] = 10.0 ** rng.uniform(-8, 2, n_seg)  # a point that every segment covers
    chord[1] = 0.0  # and one that none does
    alpha = 10.0 ** rng.uniform(-3, 3, (4, n_seg))
    got = _CoverageSums(chord, offsets, sizes).times(alpha)
    left_to_right_differs = False
    for k in range(len(alpha)):
        terms = chord * alpha[k]
        dense = np.add.reduceat(terms, offsets[:-1], axis=1)
        assert np.array_equal(got[k], dense)
        sequential = np.stack([np.cumsum(terms[:, a:b], axis=1)[:, -1] for a, b in zip(offsets[:-1], offsets[1:])], 1)
        left_to_right_differs |= not np.array_equal(sequential, dense)
    assert left_to_right_differs  # the data tell the orders of summation apart


def test_solve_fields_post_processes_its_fields_together_with_the_bits_of_one_at_a_time(monkeypatch):
    # K fields' profiles in one numpy call per step must equal each field's own post-processing bit
    # for bit (path shaping is chaotic: a rounding difference would move every later iteration)
    from mjtestbed.planning import speed_lp

    pairs = []
    together = speed_lp.SpeedLP._optimal_profiles

    def both(self, prob, geo, sums, c_robot, c_seg, phis, gradients, optimal, profiles):
        together(self, prob, geo, sums, c_robot, c_seg, phis, gradients, optimal, profiles)
        for field in optimal:
            alone = [None] * len(phis)
            together(self, prob, geo, sums, c_robot, c_seg, phis, gradients, [field], alone)
            pairs.append((profiles[field[0]], alone[field[0]]))

    monkeypatch.setattr(speed_lp.SpeedLP, "_optimal_profiles", both)
    paths, poi, phi = random_instance(5, n_robots=3, n_waypoints=9, n_poi=12)
    rng = np.random.default_rng(2)
    phis = np.vstack([phi * (1.0 + 1e-4 * rng.standard_normal(phi.shape)) for _ in range(4)] + [phi[::-1]])
    lp = SpeedLP(**KW)
    for call in range(3):
        lp.solve_fields([p + 1e-3 * call for p in paths], poi, phis, gradients=[True, True, False, True, True])
    assert len(pairs) == 15
    for a, b in pairs:
        for x, y in zip((*a.inverse_speeds, a.periods, a.coverage_times, *a.margin_gradients, a.critical_points),
                        (*b.inverse_speeds, b.periods, b.coverage_times, *b.margin_gradients, b.critical_points)):
            assert x.tobytes() == y.tobytes() and not x.flags.writeable
        assert (a.margin, a.degenerate, a.basis_of) == (b.margin, b.degenerate, b.basis_of)
    assert len({p.basis_of for p, _ in pairs}) > 1  # some fields shared a basis, some were solved


def test_vertex_reads_the_basic_rows_as_the_basis_status_says():
    # _Vertex takes the basic rows from HiGHS's basic variables (the basis's row_status list is slow to read)
    import highspy

    paths, poi, phi = random_instance(8, n_waypoints=8, n_poi=10)
    lp = SpeedLP(**KW)
    lp.solve(paths, poi, phi)
    from mjtestbed.planning.speed_lp import _chord_geometry, _CoverageSums, _problem

    prob = _problem(paths, poi)
    geo = _chord_geometry(prob.starts, prob.ends, prob.poi, KW["rho"])
    sums = _CoverageSums(geo.chord, prob.offsets, prob.sizes)
    lp._load(prob, geo, sums, np.repeat(lp._robot_consumption(prob), prob.sizes))
    cover_lower = np.where(phi > 0, phi, -np.inf)
    vertex, *_ = lp._run(prob, cover_lower, 0)
    status = vertex.basis.row_status[: len(poi)]
    basic = np.array([s == highspy.HighsBasisStatus.kBasic for s in status])
    assert np.array_equal(vertex.held, np.flatnonzero(~basic & np.isfinite(cover_lower)))
    assert np.array_equal(vertex.free_nonbasic, np.flatnonzero(~basic & ~np.isfinite(cover_lower)))
    assert np.array_equal(vertex.critical_points, np.flatnonzero(vertex.row_duals[: len(poi)] != 0.0))


def _numpy_chord_geometry(starts, ends, points, rho):
    """The chord geometry as numpy wrote it before the compiled kernel (the reference of its bits)."""
    d = ends - starts
    length = np.hypot(d[:, 0], d[:, 1])
    moving = length > 0.0
    e = d / np.where(moving, length, 1.0)[:, None]
    qx, qy = points[:, :1], points[:, 1:]
    along = qx * e[:, 0] + qy * e[:, 1] - (starts[:, 0] * e[:, 0] + starts[:, 1] * e[:, 1])
    offset = qy * e[:, 0] - qx * e[:, 1] - (starts[:, 1] * e[:, 0] - starts[:, 0] * e[:, 1])
    w2 = rho * rho - offset * offset
    cuts = (w2 > 0.0) & moving
    half = np.sqrt(np.where(cuts, w2, 0.0))
    return np.where(cuts, np.maximum(np.minimum(along + half, length) - np.maximum(along - half, 0.0), 0.0), 0.0)


def chord_case(seed: int, tangents=(1.0,)):
    """Random segments (60) with three of zero length, points (50) and, for each factor f of ``tangents``,
    one point at f rho beside segment 3 (f = 1: tangent to it): (starts, ends, points, rho)."""
    rng = np.random.default_rng(seed)
    starts = rng.uniform(0, 1, (60, 2))
    ends = starts + rng.normal(scale=0.1, size=(60, 2))
    ends[:3] = starts[:3]  # zero-length segments
    ends[3] = starts[3] + [0.05, 0.0]
    rho = [0.1, 0.06, 0.3][seed % 3]
    points = np.vstack([rng.uniform(0, 1, (50, 2)), *[starts[3] + [0.02, rho * f] for f in tangents]])
    return starts, ends, points, rho


@pytest.mark.parametrize("seed", range(6))
def test_compiled_chord_geometry_has_the_bits_of_the_numpy_formulation(seed):
    from mjtestbed.planning.speed_lp import _chord_geometry

    starts, ends, points, rho = chord_case(seed)  # the last point (nearly) tangent to segment 3
    geo = _chord_geometry(starts, ends, points, rho)
    chord = _numpy_chord_geometry(starts, ends, points, rho)
    assert geo.chord.tobytes() == chord.tobytes() and (chord > 0).any()
    assert all(np.array_equal(a, b) for a, b in zip(geo.covered, np.nonzero(chord)))


@pytest.mark.parametrize("shift", [0.0, 1e3, -7.5])
@pytest.mark.parametrize("seed", range(4))
def test_chord_kernel_skips_only_pairs_that_compute_to_zero(seed, shift):
    # The kernel computes only the pairs near each segment: held to the dense numpy formulation on
    # points at and around tangency (h = rho to within rounding), at the segments' ends, on a grid
    # as the planner's points of interest, far off the unit square and with a segment past the points
    from mjtestbed.planning.speed_lp import _chord_geometry

    rng = np.random.default_rng(100 + seed)
    rho = [0.06, 0.12, 0.3, 0.01][seed]
    starts = rng.uniform(0, 1, (80, 2))
    ends = starts + rng.normal(scale=0.1, size=(80, 2))
    ends[0] = starts[0] + [2.0, 0.0]  # reaches beyond every point
    ends[1] = starts[1]
    d = ends - starts
    e = d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-300)[:, None]
    nu = np.column_stack([-e[:, 1], e[:, 0]])
    pick = rng.integers(0, 80, 60)
    u = rng.uniform(-0.2, 1.2, 60)[:, None]
    near = starts[pick] + u * d[pick] + nu[pick] * rho * (1.0 + rng.choice([0.0, 1e-15, -1e-15, 1e-9, -1e-9], 60))[:, None]
    ends_near = ends[pick] + rng.choice([-1.0, 1.0], (60, 1)) * rho * nu[pick] * rng.uniform(0.0, 1.0, (60, 1))
    grid = np.stack(np.meshgrid((np.arange(10) + 0.5) / 10, (np.arange(10) + 0.5) / 10), -1).reshape(-1, 2)
    points = np.vstack([grid, near, ends_near]) + shift
    geo = _chord_geometry(starts + shift, ends + shift, points, rho)
    chord = _numpy_chord_geometry(starts + shift, ends + shift, points, rho)
    assert geo.chord.tobytes() == chord.tobytes() and (chord > 0).sum() > 50
    assert all(np.array_equal(a, b) for a, b in zip(geo.covered, np.nonzero(chord)))
