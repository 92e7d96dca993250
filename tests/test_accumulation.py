"""The accumulation field against the closed form of eq. (9) under a known coverage schedule."""

import numpy as np
import pytest

from mjtestbed.planning.accumulation import AccumulationField, covering_counts


def closed_form(phi, c, schedule):
    """Z after a schedule of (duration, n_covering) pieces, from Z = 0: exact piecewise solution."""
    z = 0.0
    for duration, n in schedule:
        rate = phi - c * n
        z = z + rate * duration if rate >= 0 else max(0.0, z + rate * duration)
    return z


@pytest.mark.parametrize("dt", [0.001, 0.0125, 0.25])
def test_known_schedule_matches_closed_form(dt):
    phi, c, radius = 2.0, 5.0, 0.1
    point = np.array([[0.5, 0.5]])
    on, off = np.array([[0.5, 0.55]]), np.array([[0.9, 0.9]])
    field = AccumulationField(point, np.array([phi]), consumption_rate=c, radius=radius)
    # off for 3 s, on for 0.5 s (Z drops 1.5 of its 6), off 1 s, on 4 s (hits zero and stays), off 0.75 s
    schedule = [(3.0, 0), (0.5, 1), (1.0, 0), (4.0, 1), (0.75, 0)]
    for duration, n in schedule:
        steps = int(round(duration / dt))
        assert steps * dt == pytest.approx(duration)
        for _ in range(steps):
            field.step(on if n else off, dt)
    assert field.values[0] == pytest.approx(closed_form(phi, c, schedule), abs=1e-9)
    assert field.values[0] == pytest.approx(2.0 * 0.75)  # it hit zero during the long cover


def test_two_footprints_consume_twice_as_fast():
    field = AccumulationField(np.array([[0.0, 0.0]]), np.array([1.0]), consumption_rate=3.0, radius=0.2)
    field.values[:] = 10.0
    field.step(np.array([[0.1, 0.0], [0.0, -0.1]]), 1.0)
    assert field.values[0] == pytest.approx(10.0 + 1.0 - 6.0)


def test_covering_counts_boundary_is_inclusive():
    points = np.array([[0.0, 0.0], [0.3, 0.0]])
    assert covering_counts(points, np.array([[0.1, 0.0]]), 0.2).tolist() == [1, 1]
    assert covering_counts(points, np.array([[0.1, 0.0]]), 0.1999).tolist() == [1, 0]


def plain_step(field, robot_positions, dt):
    """AccumulationField.step in numpy: the reference its compiled pass is held to."""
    rate = field.growth - field.consumption_rate * covering_counts(field.points, robot_positions, field.radius)
    np.maximum(field.values + rate * dt, 0.0, out=field.values)


def test_compiled_step_is_the_numpy_formulation_to_the_bit():
    """Robots wandering over the points, some on a footprint's boundary exactly, Z reaching 0 and
    growing again: every step's Z equals the numpy formulation's, bit for bit."""
    rng = np.random.default_rng(5)
    points = rng.uniform(0.0, 1.0, (60, 2))
    growth = rng.uniform(0.0, 50.0, 60)
    growth[:5] = 0.0
    fields = [AccumulationField(points, growth, consumption_rate=300.0, radius=0.125) for _ in range(2)]
    robots = rng.uniform(0.0, 1.0, (5, 2))
    hits = 0
    for k in range(2000):
        robots = np.clip(robots + rng.normal(0.0, 0.02, robots.shape), 0.0, 1.0)
        if k % 50 == 0:  # a robot exactly on the boundary of point 7's footprint (0.125 away in x)
            robots[0] = points[7] + [0.125, 0.0]
        fields[0].step(robots, 0.02)
        plain_step(fields[1], robots, 0.02)
        assert fields[0].values.tobytes() == fields[1].values.tobytes()
        hits += np.count_nonzero(fields[0].values == 0.0)
    assert hits > 0 and np.count_nonzero(fields[0].values) > 0
