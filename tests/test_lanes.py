"""controllers/lanes.py: an SX function evaluated in SIMD lanes against casadi's own C of it, to the bit."""

from __future__ import annotations

import ctypes

import casadi as ca
import numpy as np
import pytest
from mjtestbed.controllers.lanes import LANES, lanes_source
from mjtestbed.controllers.nmpc import NMPCConfig, build_problem
from mjtestbed.controllers.rti import _stage_functions, build_library, compiler_available

from mjtestbed.flight.world import quadrotor

pytestmark = pytest.mark.skipif(not compiler_available(), reason="no compiler")


def _compiled(function: ca.Function, tmp_path, monkeypatch, baseline: bool = False):
    """(casadi's C of `function` loaded as an external, the lane code's C function) from one library;
    baseline: the lane code compiled for the x86-64 baseline alone (no AVX2 clone to pick)."""
    monkeypatch.setenv("MJTESTBED_CACHE_DIR", str(tmp_path))
    source = lanes_source(function, "lanes_under_test")
    assert source is not None
    if baseline:
        source = "#define MJT_LANES_BASELINE_ONLY 1\n" + source
    library = build_library([function], f"lanes_{function.name()}_{baseline}", source=source)
    assert library is not None
    return ca.external(function.name(), str(library)), ctypes.CDLL(str(library)).lanes_under_test


def _lanes(call, function: ca.Function, grid: np.ndarray) -> list[np.ndarray]:
    """The lane code at the points grid (count, sum of the inputs' sizes): row k holds point k's inputs
    side by side, as the NMPC iterate's rows [x_k, u_k] do (so each input is read with the row stride).
    Returns each output (count, nrow * ncol), dense."""
    count, stride = grid.shape
    starts = np.cumsum([0] + [function.nnz_in(i) for i in range(function.n_in())])[:-1]
    outputs = [np.full((count, function.sparsity_out(o).numel()), np.nan) for o in range(function.n_out())]
    arg = (ctypes.c_void_p * len(starts))(*[grid.ctypes.data + 8 * int(s) for s in starts])
    arg_stride = (ctypes.c_longlong * len(starts))(*[stride] * len(starts))
    res = (ctypes.c_void_p * len(outputs))(*[o.ctypes.data for o in outputs])
    res_stride = (ctypes.c_longlong * len(outputs))(*[o.shape[1] for o in outputs])
    call(ctypes.c_int(count), arg, arg_stride, res, res_stride)
    return outputs


def _reference(external: ca.Function, points: list[np.ndarray]) -> list[np.ndarray]:
    """casadi's C at each point, every output densified (column-major) as the lane code writes it."""
    rows = [external.call([ca.DM(p[k]) for p in points]) for k in range(len(points[0]))]
    return [np.array([np.array(ca.densify(row[o])).ravel(order="F") for row in rows]) for o in range(external.n_out())]


def _assert_bitwise_equal(ours: list[np.ndarray], reference: list[np.ndarray]) -> None:
    """Every number the same bits (0.0 and -0.0 differ), every NaN a NaN: a NaN's sign and payload are
    whichever operand's NaN an instruction passes on, which for a + b or a * b with two NaNs depends on
    the operands' order, which the compiler may swap (IEEE 754 leaves them unspecified)."""
    for o, (a, b) in enumerate(zip(ours, reference)):
        assert a.shape == b.shape
        nan = np.isnan(a)
        assert np.array_equal(nan, np.isnan(b)), f"output {o}: NaNs differ"
        assert np.array_equal(a[~nan].view(np.uint64), b[~nan].view(np.uint64)), f"output {o} differs"


@pytest.mark.parametrize("baseline", [False, True])
def test_the_nmpc_stage_linearisation_in_lanes_is_casadis_to_the_bit(baseline, tmp_path, monkeypatch):
    problem = build_problem(quadrotor.default_params(), NMPCConfig())
    stage_lin = _stage_functions(problem)[0]
    external, call = _compiled(stage_lin, tmp_path, monkeypatch, baseline)
    rng = np.random.default_rng(3)
    for count in (1, LANES - 1, LANES, LANES + 1, 10, 3 * LANES + 2):
        x = rng.standard_normal((count, problem.nx))
        x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1)[:, None]
        u = np.c_[0.3 + 0.1 * rng.standard_normal(count), 5.0 * rng.standard_normal((count, 3))]
        if count > 2:  # a huge velocity, a non-unit quaternion, a NaN and an infinity
            x[0, 3:6] = [4e3, -3e3, 1e2]
            x[1, 6:10] = [2.0, -0.5, 0.1, 3.0]
            x[2, 4], u[-1, 2] = np.nan, np.inf
        _assert_bitwise_equal(_lanes(call, stage_lin, np.c_[x, u]), _reference(external, [x, u]))


def test_every_translated_instruction_is_casadis_to_the_bit(tmp_path, monkeypatch):
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y", 2)
    outputs = [ca.sqrt(x[0] * x[0] + 1.0), ca.sin(x[1]) * ca.cos(y[0]), ca.tan(x[2] / 7.0), ca.exp(-x[0]),
               ca.log(1.0 + y[1] * y[1]), x[1] ** y[0], ca.atan2(x[2], y[1]), 1.0 / (y[0] - 0.25), -2 * x[1],
               x[0] - y[1] / 3.0, ca.sparsify(ca.DM([0.0, 1.0])) * y[0]]
    function = ca.Function("mixed", [x, y], [ca.vertcat(*outputs[:5]), ca.vertcat(*outputs[5:10]), outputs[10]])
    external, call = _compiled(function, tmp_path, monkeypatch)
    rng = np.random.default_rng(11)
    x, y = rng.standard_normal((7, 3)), np.abs(rng.standard_normal((7, 2)))
    _assert_bitwise_equal(_lanes(call, function, np.c_[x, y]), _reference(external, [x, y]))


def test_an_instruction_without_a_lane_form_gives_no_lane_code():
    x = ca.SX.sym("x", 2)
    assert lanes_source(ca.Function("f", [x], [ca.fmax(x[0], x[1])]), "f_lanes") is None
    assert lanes_source(ca.Function("g", [ca.MX.sym("x")], [ca.MX.sym("x") * 0]), "g_lanes") is None


def test_the_nmpc_stage_linearisation_has_lane_code():
    """The fleet's one-call step runs stage_lin in lanes (controllers/fleet_rti.py); were an instruction of the
    NMPC model untranslated, it would silently run casadi's scalar code instead."""
    problem = build_problem(quadrotor.default_params(), NMPCConfig())
    assert lanes_source(_stage_functions(problem)[0], "mjt_stage_lin") is not None
