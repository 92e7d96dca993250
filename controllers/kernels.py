"""The mixer and the inner body-rate loop as compiled per-robot kernels: the one definition of their arithmetic.

`Mixer.thrusts_many` and `BodyRateLoop.thrusts_many` call these, and so does the physics fleet's
fused per-physics-step loop (mjtestbed/flight/stepping.py), which runs them for every robot inside
one compiled call per control period: all three give the same bits for the same inputs.

Why the sums are fused multiply-adds in index order: the mixer's product A^-1 w was a BLAS matrix
product, whose order and use of FMA depend on the BLAS kernel the CPU selects; here the order is
written down, s = fma(a_3, b_3, fma(a_2, b_2, fma(a_1, b_1, a_0 b_0))), which is what OpenBLAS's
Haswell dgemm does for two or more rows (so the fleet's numbers did not move), and `llvm.fma` is
correctly rounded on every machine (a hardware FMA or libm's fma), so the result no longer depends
on which BLAS kernel runs.

Imported lazily by mixer.py and inner.py (numba stays off the CLI's start-up path); compiled on
first use and cached (`cache=True`).
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic


@intrinsic
def fma(typingctx, a, b, c):
    """a * b + c rounded once (LLVM's llvm.fma.f64)."""
    signature = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, sig, args):
        double = ir.DoubleType()
        function = builder.module.declare_intrinsic("llvm.fma", [double], ir.FunctionType(double, [double] * 3))
        return builder.call(function, [context.cast(builder, v, t, types.float64) for v, t in zip(args, sig.args)])

    return signature, codegen


@numba.njit(cache=True)
def saturated_row(wrench, inverse, lo, hi, out):
    """Rotor thrusts (4,) into `out` for a finite wrench (4,) the rotors cannot produce exactly.

    Priorities (Mixer's docstring): roll/pitch torques kept (scaled only if they alone span more
    than the band), then the collective thrust (moved as little as roll/pitch need), then yaw (the
    largest fraction that fits). The final clip only removes rounding.
    """
    roll_pitch = np.empty(4)
    for i in range(4):
        roll_pitch[i] = fma(inverse[i, 2], wrench[2], inverse[i, 1] * wrench[1])
    spread = roll_pitch.max() - roll_pitch.min()
    if spread > hi - lo:
        roll_pitch *= (hi - lo) / spread
    base = np.empty(4)
    for i in range(4):
        base[i] = inverse[i, 0] * wrench[0] + roll_pitch[i]
    shift = max(0.0, lo - base.min()) - max(0.0, base.max() - hi)
    scale = 1.0
    for i in range(4):
        base[i] += shift
        y = inverse[i, 3] * wrench[3]
        if y > 0:
            scale = min(scale, (hi - base[i]) / y)
        elif y < 0:
            scale = min(scale, (lo - base[i]) / y)
    scale = max(scale, 0.0)
    for i in range(4):
        out[i] = min(max(base[i] + scale * (inverse[i, 3] * wrench[3]), lo), hi)


@numba.njit(cache=True)
def mix_row(wrench, inverse, lo, hi, out):
    """Rotor thrusts (4,) into `out` for a wrench (4,) [T, tau_x, tau_y, tau_z]: A^-1 w when it is
    within [lo, hi] on every rotor, else `saturated_row`; NaN when the wrench is not finite."""
    inside = True
    for i in range(4):
        t = fma(inverse[i, 3], wrench[3], fma(inverse[i, 2], wrench[2], fma(inverse[i, 1], wrench[1],
                                                                            inverse[i, 0] * wrench[0])))
        out[i] = t
        if not (lo <= t <= hi):  # (False for NaN)
            inside = False
    if inside:
        return
    for i in range(4):
        if not np.isfinite(wrench[i]):
            out[:] = np.nan
            return
    saturated_row(wrench, inverse, lo, hi, out)


@numba.njit(cache=True)
def mix_rows(wrenches, inverse, lo, hi, out):
    """`mix_row` of every row of wrenches (n, 4) into out (n, 4)."""
    for r in range(wrenches.shape[0]):
        mix_row(wrenches[r], inverse, lo, hi, out[r])


@numba.njit(cache=True)
def lead_row(wanted, produced, lo, hi, lag_compensation):
    """The motor-lag lead in place: wanted (4,) <- wanted + c (wanted - produced) clipped to [lo, hi]
    (c = 0: wanted as it is, not clipped)."""
    if lag_compensation == 0.0:
        return
    for i in range(4):
        command = wanted[i] + lag_compensation * (wanted[i] - produced[i])
        if command < lo:  # (NaN passes through, as np.maximum / np.minimum let it)
            command = lo
        if command > hi:
            command = hi
        wanted[i] = command


@numba.njit(cache=True)
def lead_rows(wanted, produced, lo, hi, lag_compensation):
    """`lead_row` of n robots: wanted, produced (n, 4), wanted changed in place."""
    for r in range(wanted.shape[0]):
        lead_row(wanted[r], produced[r], lo, hi, lag_compensation)


@numba.njit(cache=True)
def rate_loop_row(setpoint, rates, produced, inertia_gains, gyroscopic, inverse, lo, hi, lag_compensation, out,
                  wrench):
    """One robot's inner rate loop: setpoint (4,) [T, omega_des], body rates (3,), rotor thrusts
    produced now (4,) -> rotor commands (4,) into `out`; wrench (4,) is scratch (the caller's, so that a
    loop over robots and physics steps allocates nothing per call).

    tau = J K (omega_des - omega) + omega x J omega (J diagonal: (J_z - J_y) w_y w_z, ...), the
    wrench [T, tau] mixed, then the motor-lag lead wanted + c (wanted - produced) clipped to the
    rotor limits (c = 0: no lead, no clip).
    """
    wrench[0] = setpoint[0]
    wrench[1] = inertia_gains[0] * (setpoint[1] - rates[0]) + gyroscopic[0] * (rates[1] * rates[2])
    wrench[2] = inertia_gains[1] * (setpoint[2] - rates[1]) + gyroscopic[1] * (rates[2] * rates[0])
    wrench[3] = inertia_gains[2] * (setpoint[3] - rates[2]) + gyroscopic[2] * (rates[0] * rates[1])
    mix_row(wrench, inverse, lo, hi, out)
    lead_row(out, produced, lo, hi, lag_compensation)


@numba.njit(cache=True)
def rate_loop_rows(setpoints, rates, produced, inertia_gains, gyroscopic, inverse, lo, hi, lag_compensation, out):
    """`rate_loop_row` of n robots: setpoints (n, 4), rates (n, 3), produced (n, 4) -> out (n, 4)."""
    wrench = np.empty(4)
    for r in range(setpoints.shape[0]):
        rate_loop_row(setpoints[r], rates[r], produced[r], inertia_gains, gyroscopic, inverse, lo, hi,
                      lag_compensation, out[r], wrench)
