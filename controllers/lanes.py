"""C that evaluates an SX casadi Function at several points at once, one point per SIMD lane.

Why: the NMPC's stage linearisation (`stage_lin` of controllers/rti.py: one RK4 step and its two
Jacobians) is ~7000 scalar multiplications and additions per stage, evaluated for all N stages of
every robot in each control period, and casadi's C evaluates them one stage after the other, one
double at a time. The stages are independent and run the very same instruction sequence, so here that
sequence is written once over GCC's vector type of `LANES` doubles: lane l evaluates point l.

Bit for bit casadi's own C: each instruction becomes the same IEEE operation (+, -, *, /, negation,
2 x, x x, 1 / x) lane by lane, or the same libm call on each lane, on the same operands in the same order, with no fused multiply-add (the
library is compiled with -ffp-contract=off and no target here has FMA enabled). Only the
instructions below are translated; a function using any other one gets no lane code (`lanes_source`
gives None and the caller keeps casadi's). tests/test_fleet_rti.py holds the result to casadi's
evaluation of the same function, to the bit.

The exported function is compiled twice (GCC's target_clones: AVX2 where the CPU has it, the
x86-64 baseline's SSE2 otherwise), the choice made when the library loads: the same numbers either way
(tests/test_lanes.py also builds the baseline alone, MJT_LANES_BASELINE_ONLY defined).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["LANES", "lanes_source"]

LANES = 4  # one AVX2 register of doubles (two SSE2 registers on the baseline target)

_BINARY = {ca.OP_ADD: "({0}+{1})", ca.OP_SUB: "({0}-{1})", ca.OP_MUL: "({0}*{1})", ca.OP_DIV: "({0}/{1})"}
_UNARY = {ca.OP_NEG: "(-{0})", ca.OP_TWICE: "(2.*{0})", ca.OP_SQ: "({0}*{0})", ca.OP_INV: "(1./{0})",
          ca.OP_ASSIGN: "{0}"}
# libm's functions, called lane by lane (as casadi's C calls them on each double)
_LIBM = {ca.OP_SQRT: "sqrt", ca.OP_SIN: "sin", ca.OP_COS: "cos", ca.OP_TAN: "tan", ca.OP_EXP: "exp",
         ca.OP_LOG: "log", ca.OP_POW: "pow", ca.OP_ATAN2: "atan2"}


def _body(function: ca.Function) -> list[str] | None:
    """The function's instructions as C statements on vector locals w<i> (None for an unsupported one).

    Inputs: `arg[i * LANES + l]` is lane l's input i (its nonzeros); outputs: the nonzero j of output o
    goes to res[o * LANES + l][dense index of j in the column-major nrow x ncol output], lanes < valid."""
    lines = []
    for k in range(function.n_instructions()):
        op = function.instruction_id(k)
        inputs, outputs = function.instruction_input(k), function.instruction_output(k)
        if op == ca.OP_INPUT:
            i, nz = inputs
            lanes = ", ".join(f"arg[{i * LANES + lane}][{nz}]" for lane in range(LANES))
            lines.append(f"w{outputs[0]} = (mjt_lanes){{{lanes}}};")
        elif op == ca.OP_OUTPUT:
            o, nz = outputs
            sparsity = function.sparsity_out(o)
            dense = sparsity.row()[nz] + sparsity.get_col()[nz] * sparsity.size1()
            lines.append(f"for (l = 0; l < valid; l++) res[{o} * {LANES} + l][{dense}] = w{inputs[0]}[l];")
        elif op == ca.OP_CONST:
            value = function.instruction_constant(k)
            lines.append(f"w{outputs[0]} = (mjt_lanes){{{', '.join([float(value).hex()] * LANES)}}};")
        elif op in _BINARY:
            lines.append(f"w{outputs[0]} = " + _BINARY[op].format(*(f"w{i}" for i in inputs)) + ";")
        elif op in _UNARY:
            lines.append(f"w{outputs[0]} = " + _UNARY[op].format(f"w{inputs[0]}") + ";")
        elif op in _LIBM:
            operands = ", ".join(f"w{i}[l]" for i in inputs)
            lines.append(f"for (l = 0; l < {LANES}; l++) w{outputs[0]}[l] = {_LIBM[op]}({operands});")
        else:
            return None
    return lines


def _structural_zeros(function: ca.Function) -> list[str]:
    """Statements writing 0 to every entry of each dense output that is not one of its nonzeros."""
    lines = []
    for o in range(function.n_out()):
        sparsity = function.sparsity_out(o)
        filled = np.zeros(sparsity.numel(), dtype=bool)
        filled[np.array(sparsity.row()) + np.array(sparsity.get_col()) * sparsity.size1()] = True
        for index in np.flatnonzero(~filled):
            lines.append(f"for (l = 0; l < valid; l++) res[{o} * {LANES} + l][{index}] = 0.0;")
    return lines


def lanes_source(function: ca.Function, name: str) -> str | None:
    """C defining `void name(int count, const double *const *arg, const long long *arg_stride,
    double *const *res, const long long *res_stride)`: `function` (an SX Function) at `count` points,
    point p's input i at arg[i] + p arg_stride[i] (its nonzeros), its output o written densely
    (column-major, zeros included) at res[o] + p res_stride[o]; None when an instruction has no lane form.

    The points go through in blocks of LANES; a last, partial block repeats its last point in the
    unused lanes, whose results are not written."""
    if not function.is_a("SXFunction"):
        return None
    body = _body(function)
    if body is None:
        return None
    n_in, n_out = function.n_in(), function.n_out()
    work = ", ".join(f"w{i}" for i in range(function.sz_w()))
    statements = "\n  ".join(_structural_zeros(function) + body)
    return f"""
typedef double mjt_lanes __attribute__((vector_size({8 * LANES})));

static inline __attribute__((always_inline)) void {name}_block(const double *const *arg, double *const *res,
                                                               int valid) {{
  int l;
  mjt_lanes {work};
  {statements}
}}

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && !defined(MJT_LANES_BASELINE_ONLY)
__attribute__((target_clones("avx2", "default")))
#endif
void {name}(int count, const double *const *arg, const long long *arg_stride, double *const *res,
            const long long *res_stride) {{
  const double *a[{n_in * LANES}];
  double *r[{n_out * LANES}];
  for (int p = 0; p < count; p += {LANES}) {{
    const int valid = count - p < {LANES} ? count - p : {LANES};
    for (int i = 0; i < {n_in}; i++)
      for (int l = 0; l < {LANES}; l++) a[i * {LANES} + l] = arg[i] + (p + (l < valid ? l : valid - 1)) * arg_stride[i];
    for (int o = 0; o < {n_out}; o++)
      for (int l = 0; l < {LANES}; l++) r[o * {LANES} + l] = res[o] + (p + (l < valid ? l : valid - 1)) * res_stride[o];
    {name}_block(a, r, valid);
  }}
}}
"""
