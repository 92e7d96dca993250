"""controllers/nmpc_kernels.py against the numpy formulation of the same arithmetic, bit for bit.

The plain functions below are what controllers/nmpc.py computed in numpy before these kernels (the
reference: every number the kernels give must be theirs), np.einsum's row sums of squares included.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from mjtestbed.controllers.base import FleetReference, TrackingReference
from mjtestbed.controllers.nmpc import NMPCConfig, NMPCController, flat_attitudes, stage_references

from mjtestbed.flight.world import quadrotor


def _plain_zero_yaw_attitudes(thrust_vectors: np.ndarray) -> np.ndarray:
    b3 = thrust_vectors / np.sqrt(np.einsum("ij,ij->i", thrust_vectors, thrust_vectors))[:, None]
    tilt_w, tilt_x, tilt_y = 1.0 + b3[:, 2], -b3[:, 1], b3[:, 0]
    scale = 1.0 / np.sqrt(tilt_w * tilt_w + tilt_x * tilt_x + tilt_y * tilt_y)
    out = np.zeros((len(b3), 4))
    np.multiply(scale, tilt_w, out=out[:, 0])
    np.multiply(scale, tilt_x, out=out[:, 1])
    np.multiply(scale, tilt_y, out=out[:, 2])
    return out


def _plain_stage_references(params, reference) -> np.ndarray:
    position = reference.position
    rows = position.shape[:-1]
    out = np.zeros(rows + (14,))
    flat = out.reshape(-1, 14)
    velocity = reference.velocity.reshape(-1, 3)
    flat[:, 0:3] = position.reshape(-1, 3)
    flat[:, 3:6] = velocity
    force = np.asarray(params.linear_drag, dtype=float) * velocity
    if reference.acceleration is not None:
        force += params.mass * reference.acceleration.reshape(-1, 3)
    force[:, 2] = np.maximum(force[:, 2] + params.mass * params.gravity, 0.1 * params.mass * params.gravity)
    if reference.yaw is None:
        flat[:, 6:10] = _plain_zero_yaw_attitudes(force)
    else:
        flat[:, 6:10] = flat_attitudes(force, reference.yaw.reshape(-1))
    flat[:, 10] = np.sqrt(np.einsum("ij,ij->i", force, force))
    return out


def _plain_state_vectors(positions, velocities, quaternions) -> np.ndarray:
    x = np.concatenate((positions, velocities, quaternions), axis=1)
    q = x[:, 6:10]
    w, i, j, k = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    norm = np.sqrt(((w * w + i * i) + j * j) + k * k)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(w >= 0, 1.0, -1.0) / norm
        q *= np.where(norm > 0, scale, math.nan)[:, None]
    return x


def _plain_shifted(X: np.ndarray, U: np.ndarray, below, above, weight, u_index) -> tuple[np.ndarray, np.ndarray]:
    """Plans X (..., N+1, 10), U (..., N, 4) along a shift table: interpolated, quaternions normalised."""
    X_below = X[..., below, :]
    out = X_below + weight[:, None] * (X[..., above, :] - X_below)
    with np.errstate(divide="ignore", invalid="ignore"):
        quaternions = out[..., 6:10]
        rows = quaternions.reshape(-1, 4)
        quaternions /= np.sqrt(np.einsum("ij,ij->i", rows, rows)).reshape(quaternions.shape[:-1] + (1,))
    return out, U[..., u_index, :]


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """The same bits for every number (0.0 and -0.0 differ) and NaN where the other has NaN (a NaN's sign
    is whichever operand's NaN an instruction passes on, not part of the arithmetic)."""
    nan = np.isnan(a)
    return a.shape == b.shape and np.array_equal(nan, np.isnan(b)) and np.array_equal(
        a[~nan].view(np.uint64), b[~nan].view(np.uint64))


def _wide(rng, shape) -> np.ndarray:
    """Normal numbers over a wide range of magnitudes (where a different summation order shows)."""
    return rng.standard_normal(shape) * np.exp(rng.uniform(-6, 6, shape))


@pytest.fixture(scope="module")
def params():
    return quadrotor.default_params()


# the NaN and zero rows below are on purpose (the kernels must give numpy's NaNs): numpy's warning about them is not news
NAN_ROWS = pytest.mark.filterwarnings("ignore:invalid value encountered in divide:RuntimeWarning")


@NAN_ROWS
@pytest.mark.parametrize("extras", ["none", "acceleration", "acceleration_and_yaw"])
def test_stage_references_are_the_numpy_formulas_to_the_bit(extras, params):
    rng = np.random.default_rng(5)
    n, h = 16, 11
    position, velocity = _wide(rng, (n, h, 3)), _wide(rng, (n, h, 3))
    acceleration = _wide(rng, (n, h, 3)) if extras != "none" else None
    yaw = rng.uniform(-3, 3, (n, h)) if extras == "acceleration_and_yaw" else None
    if acceleration is not None:
        acceleration[0, 0] = [0.0, 0.0, -30.0]  # thrust down: clamped to 0.1 m g up
        acceleration[0, 1] = [np.nan, 0.0, np.nan]
    velocity[1, 2] = [np.inf, 0.0, 1.0]
    fleet = FleetReference(np.arange(h) * 0.08, position, velocity, acceleration, yaw)
    assert _same(stage_references(params, fleet), _plain_stage_references(params, fleet))
    one = TrackingReference.of_arrays(fleet.times, position[3], velocity[3])
    assert _same(stage_references(params, one), _plain_stage_references(params, one))


@NAN_ROWS
def test_zero_yaw_attitudes_are_the_numpy_formulas_to_the_bit():
    rng = np.random.default_rng(9)
    thrust = _wide(rng, (2000, 3))
    thrust[:, 2] = np.abs(thrust[:, 2])
    thrust[0] = [0.0, 0.0, 0.0]
    assert _same(flat_attitudes(thrust, None), _plain_zero_yaw_attitudes(thrust))


def test_state_vectors_are_the_numpy_formulas_to_the_bit():
    from mjtestbed.controllers.nmpc import _state_vectors

    rng = np.random.default_rng(13)
    n = 500
    positions, velocities, quaternions = _wide(rng, (n, 3)), _wide(rng, (n, 3)), _wide(rng, (n, 4))
    quaternions[0] = 0.0  # no attitude: NaN
    quaternions[1, 0] = np.nan
    quaternions[2] = [-0.0, 0.5, 0.5, 0.5]
    quaternions[3, 0] = -1e-300
    ours = _state_vectors(positions, velocities, quaternions)
    assert _same(ours, _plain_state_vectors(positions, velocities, quaternions))
    for r in (0, 5):  # one robot alone: the same row
        assert _same(_state_vectors(positions[r:r + 1], velocities[r:r + 1], quaternions[r:r + 1]), ours[r:r + 1])


@pytest.mark.parametrize("shift_periods", [1, 2, 7])
def test_shifted_plans_are_the_numpy_formulas_to_the_bit(shift_periods, params):
    from mjtestbed.controllers import nmpc_kernels

    controller = NMPCController(params, NMPCConfig(jit=False))
    below, above, weight, u_index = controller._shift_table(shift_periods * controller.control_dt)
    rng = np.random.default_rng(shift_periods)
    X, U = _wide(rng, (16, len(below), 10)), _wide(rng, (16, len(u_index), 4))
    X[0, 3, 6:10] = 0.0
    X[1, 4, 7] = np.nan
    X_out, U_out = np.empty_like(X), np.empty_like(U)
    nmpc_kernels.shifted_rows(X, U, below, above, weight, u_index, X_out, U_out)
    X_plain, U_plain = _plain_shifted(X, U, below, above, weight, u_index)
    assert _same(X_out, X_plain) and _same(U_out, U_plain)
    for r in (0, 1, 2):  # one plan alone (the per-robot warm start): the same rows
        X_one, U_one = _plain_shifted(X[r], U[r], below, above, weight, u_index)
        assert _same(X_out[r], X_one) and _same(U_out[r], U_one)


def test_a_solution_of_fields_is_the_dataclasss_own():
    """OcpSolution.of_fields (the fleet's per-robot solutions) sets exactly the fields __init__ sets, frozen."""
    import dataclasses

    from mjtestbed.controllers.problem import OcpSolution

    values = {f.name: object() for f in dataclasses.fields(OcpSolution)}
    fast, plain = OcpSolution.of_fields(**values), OcpSolution(**values)
    assert type(fast) is OcpSolution and vars(fast) == vars(plain)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.cost = 0.0
