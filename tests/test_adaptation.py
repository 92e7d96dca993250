"""The adaptation law: stable at gamma = 3000, projection, consensus, a non-increasing V."""

import numpy as np
import pytest

from mjtestbed.planning.adaptation import AdaptationGains, ParameterEstimator


def learned(n_robots, gains, *, samples=200, seed=0):
    """Estimators that have integrated exact measurements phi = K^T a of random, rich samples."""
    rng = np.random.default_rng(seed)
    truth = rng.uniform(0, 10, size=4)
    truth[1] = 0.0
    estimator = ParameterEstimator(n_robots, 4, gains)
    for _ in range(samples):
        k = rng.uniform(0, 1, size=(n_robots, 4))
        estimator.observe(k, k @ truth, 0.01, weight=gains.learning_weight)
    return estimator, truth


def test_backward_euler_is_stable_where_explicit_euler_diverges():
    gains = AdaptationGains(gamma=3000.0, consensus=0.0)
    estimator, truth = learned(1, gains)
    dt = 0.01
    lam = estimator.information[0]
    assert dt * gains.gamma * np.linalg.eigvalsh(lam).max() > 2  # explicit Euler would be unstable here
    explicit = np.zeros(4)
    for _ in range(50):
        explicit = explicit - dt * gains.gamma * (lam @ explicit - estimator.measurements[0])
    assert np.linalg.norm(explicit - truth) > 1e3  # it diverged
    errors = []
    for _ in range(50):
        estimator.step(dt, b_terms=np.zeros((1, 4)), positions=np.zeros((1, 2)))
        errors.append(np.linalg.norm(estimator.estimates[0] - truth))
    assert np.all(np.diff(errors) <= 1e-12)  # monotone
    assert errors[-1] < 1e-6 * np.linalg.norm(truth)


def test_projection_keeps_estimates_non_negative():
    gains = AdaptationGains(gamma=3000.0, consensus=0.0)
    estimator = ParameterEstimator(1, 2, gains)
    # a measurement that the unconstrained least squares would explain with a negative parameter
    k = np.array([[1.0, 1.0]])
    estimator.observe(k, np.array([-5.0]), 1.0, weight=1.0)
    for _ in range(20):
        estimator.step(0.01, b_terms=np.array([[100.0, 0.0]]), positions=np.zeros((1, 2)))
        assert np.all(estimator.estimates >= 0)
    assert np.allclose(estimator.estimates, 0.0)


def test_consensus_brings_a_robot_without_measurements_to_the_others_estimate():
    gains = AdaptationGains(gamma=3000.0, consensus=20.0)
    estimator, truth = learned(2, gains)
    estimator.information[1] = 0.0  # robot 1 saw nothing: it can only learn through consensus
    estimator.measurements[1] = 0.0
    for _ in range(2000):
        estimator.step(0.01, b_terms=np.zeros((2, 4)), positions=np.zeros((2, 2)))
    assert np.linalg.norm(estimator.estimates[1] - estimator.estimates[0]) < 1e-3 * np.linalg.norm(truth)


def test_lyapunov_part_does_not_rise_with_consensus_and_projection():
    gains = AdaptationGains(gamma=3000.0, consensus=20.0)
    estimator, truth = learned(3, gains, seed=4)
    estimator.estimates = np.abs(np.random.default_rng(5).normal(0, 20, size=(3, 4)))
    values = []
    for _ in range(100):
        estimator.step(0.01, b_terms=np.zeros((3, 4)), positions=np.zeros((3, 2)))
        values.append(0.5 * np.sum(estimator.errors(truth) ** 2))
    assert np.all(np.diff(values) <= 1e-9 * values[0])


def test_distance_limited_consensus_weights():
    from mjtestbed.planning.adaptation import consensus_weights

    gains = AdaptationGains(consensus=20.0, max_distance=0.5)
    w = consensus_weights(np.array([[0.0, 0.0], [0.25, 0.0], [1.0, 0.0]]), gains)
    assert w[0, 1] == pytest.approx(10.0) and w[0, 2] == 0.0 and w[0, 0] == 0.0
    assert np.allclose(w, w.T)
