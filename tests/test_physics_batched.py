"""The physics fleet's per-period bookkeeping batched over the robots (mjtestbed/flight/physics.py) against
its plain per-robot formulation, to the bit: the references and the separation filter's step from one
sample of the followers, and the separation's move of every touched robot's horizon at once."""

from __future__ import annotations

import copy

import numpy as np
from mjtestbed.controllers.base import FleetReference

from mjtestbed import scenario as scenarios
from mjtestbed.flight.frames import WorldFrame
from mjtestbed.flight.physics import PhysicsFleet, separated_references
from mjtestbed.runtime.loop import initial_paths

DT = 0.02


def swarm_fleet() -> PhysicsFleet:
    """The swarm16 scenario's 16 robots on their initial paths, separation on."""
    scenario = scenarios.load_scenario("swarm16")
    frame = WorldFrame(scenario.world.scale, scenario.world.altitude)
    return PhysicsFleet(scenario, initial_paths(scenario), scenario.speeds.learning, frame)


def test_one_sample_gives_the_references_and_the_filters_step_of_two():
    fleet = swarm_fleet()
    rng = np.random.default_rng(5)
    for follower in fleet.followers:  # somewhere along its path, mid-blend to a moved one
        follower.advance(float(rng.uniform(0.0, 3.0)))
        follower.set_path(follower.waypoints + rng.normal(0.0, 0.01, follower.waypoints.shape), blend=0.1)
        follower.advance(0.03)
    fleet.separation.offset = rng.normal(0.0, 0.05, fleet.separation.offset.shape)  # some robots offset
    plain_filter = copy.deepcopy(fleet.separation)
    references, separation = fleet._sample_and_separate(DT)
    fleet.separation, batched_filter = plain_filter, fleet.separation
    plain_references, plain_separation = fleet.sample_references(), fleet._separate(DT)
    assert references.times is plain_references.times
    for name in ("position", "velocity"):
        batched, plain = getattr(references, name), getattr(plain_references, name)
        assert batched.flags.c_contiguous and batched.shape == plain.shape and batched.tobytes() == plain.tobytes()
    assert all(a.tobytes() == b.tobytes() for a, b in zip(separation, plain_separation))
    assert batched_filter.offset.tobytes() == plain_filter.offset.tobytes()


def plain_move(position, velocity, offsets, rates, rate):
    """Horizons (M, H, 3), in place, moved by the predicted offsets and rates (M, H, 2), the first
    sample's velocity the path's plus the step's rate (M, 2): the numpy formulation of physics._move_rows."""
    first = velocity[:, 0, :2] + rate
    position[:, :, :2] += offsets
    velocity[:, :, :2] += rates
    velocity[:, 0, :2] = first


def test_the_horizons_of_all_moved_robots_are_moved_as_each_ones_own():
    """The FleetReference branch (every robot's horizon predicted and moved at once) against the list
    branch (the robots' TrackingReferences, each moved on its own): robots with an offset, with only a
    rate, and untouched ones (bit for bit their nominal references)."""
    fleet = swarm_fleet()
    references = fleet.sample_references()
    rng = np.random.default_rng(8)
    n = len(fleet.followers)
    offset, rate = rng.normal(0.0, 0.08, (n, 2)), rng.normal(0.0, 0.3, (n, 2))
    offset[:4], rate[:2] = 0.0, 0.0  # robots 0, 1 without either; 2, 3 with a rate only
    batched = separated_references(references, offset, rate, fleet.separation, fleet._nominal_at)
    plain = separated_references([references[r] for r in range(n)], offset, rate, fleet.separation, fleet._nominal_at)
    assert isinstance(batched, FleetReference)
    offsets, rates = fleet.separation.predict(references.position[:, :, :2], references.times, offset)
    untouched = 0
    for r in range(n):
        assert batched.position[r].tobytes() == plain[r].position.tobytes(), r
        assert batched.velocity[r].tobytes() == plain[r].velocity.tobytes(), r
        if not (offsets[r].any() or rates[r].any() or rate[r].any()):
            assert batched.position[r].tobytes() == references.position[r].tobytes()
            untouched += 1
        else:  # moved as the plain formulation moves it
            position, velocity = references.position[r:r + 1].copy(), references.velocity[r:r + 1].copy()
            plain_move(position, velocity, offsets[r:r + 1], rates[r:r + 1], rate[r:r + 1])
            assert batched.position[r].tobytes() == position[0].tobytes(), r
            assert batched.velocity[r].tobytes() == velocity[0].tobytes(), r
    assert 0 < untouched < n
    assert not np.shares_memory(batched.position, references.position)  # the followers' arrays untouched
    moved = np.empty(n, dtype=bool)  # the prediction's moved robots: those whose offsets or rates are not all 0
    fleet.separation.predict(references.position[:, :, :2], references.times, offset, moved=moved)
    assert np.array_equal(moved, offsets.any(axis=(1, 2)) | rates.any(axis=(1, 2))) and 0 < moved.sum() < n
    owned = FleetReference(references.times, references.position.copy(), references.velocity.copy())
    in_place = separated_references(owned, offset, rate, fleet.separation, fleet._nominal_at, owned=True)
    assert in_place.position is owned.position and in_place.velocity is owned.velocity  # moved in place, not copied
    assert in_place.position.tobytes() == batched.position.tobytes()
    assert in_place.velocity.tobytes() == batched.velocity.tobytes()


def test_the_counts_are_each_controllers_as_a_dict():
    """PhysicsFleet.counts (read by the health check every iteration) is asdict of each controller's
    ControllerCounts, after some flight."""
    from dataclasses import asdict

    fleet = swarm_fleet()
    for _ in range(5):
        fleet.advance(DT)
    counts = fleet.counts()
    assert counts == {f"robot_{r}": asdict(c.counts) for r, c in enumerate(fleet.controllers)}
    assert counts["robot_0"]["updates"] == 5


def test_new_lp_speeds_reach_the_controllers_continuous_in_velocity():
    """The fleet's followers take up speeds.accel_max (environment units / s^2; the kinematic fleet's
    step): new speeds mid-flight, as every shaping iteration sets them, leave the first horizon point's
    velocity where it was, and each period after moves it by at most accel_max * dt (in metres: x scale)."""
    from mjtestbed.flight.fleet import KinematicFleet

    fleet = swarm_fleet()
    scenario = scenarios.load_scenario("swarm16")
    assert all(f.accel_limit == scenario.speeds.accel_max < np.inf for f in fleet.followers)
    kinematic = KinematicFleet(initial_paths(scenario), scenario.speeds.learning, fleet.frame)
    assert all(f.accel_limit == np.inf for f in kinematic.followers)
    for _ in range(30):  # past the take-off's ramp (0.5 s to the learning speed)
        fleet.advance(DT)
    before = fleet.sample_references().velocity[:, 0].copy()
    slow = [np.full(f.n_segments, scenario.speeds.v_min) for f in fleet.followers]
    fleet.set_paths([f.waypoints for f in fleet.followers], slow, speed_limit=scenario.speeds.v_max)
    after = fleet.sample_references().velocity[:, 0]
    np.testing.assert_allclose(after, before, rtol=0, atol=1e-12)
    step = scenario.speeds.accel_max * fleet.frame.scale * DT
    held = 0
    for _ in range(30):
        fleet.advance(DT)
        now = fleet.sample_references().velocity[:, 0]
        speeds = np.hypot(now[:, 0], now[:, 1]), np.hypot(before[:, 0], before[:, 1])
        on_segment = [f.speed_excess != 0.0 for f in fleet.followers]  # a waypoint passed: the path turns
        assert np.all(np.abs(speeds[0] - speeds[1])[on_segment] <= step + 1e-12)
        held += sum(on_segment)
        before = now.copy()
    assert held > 100 and any(f.speed_excess == 0.0 for f in fleet.followers)


def test_the_references_start_at_rest_and_take_up_their_speed_at_accel_max():
    """The quadrotors start at rest, so do the physics fleet's references: speed 0 at t = 0, then
    a t (a = speeds.accel_max x world.scale, m/s^2) until the learning speed (or the first waypoint,
    where the LP's speeds step anyway); the kinematic fleet's points, the paper's, fly it at once."""
    from mjtestbed.flight.fleet import KinematicFleet

    fleet = swarm_fleet()
    scenario = scenarios.load_scenario("swarm16")
    scale, accel, speed = fleet.frame.scale, scenario.speeds.accel_max, scenario.speeds.learning
    # every robot starts on its first segment, longer than the ramp
    assert all(f.segment == 0 and f.fraction == 0.0 and f._lengths[0] > speed**2 / (2 * accel) for f in fleet.followers)
    speeds = np.linalg.norm(fleet.sample_references().velocity, axis=-1)  # the horizon at t = 0, (N, H+1)
    expected = np.minimum(accel * fleet.controllers[0].reference_times, speed) * scale
    np.testing.assert_allclose(speeds, np.broadcast_to(expected, speeds.shape), rtol=0, atol=1e-12)
    start = np.array([f.position for f in fleet.followers])
    for _ in range(10):  # and the points fly it: a t^2 / 2 in the 0.2 s the speed ramps
        fleet.advance(DT)
    moved = np.linalg.norm(np.array([f.position for f in fleet.followers]) - start, axis=1)
    np.testing.assert_allclose(moved, 0.5 * accel * (10 * DT) ** 2, rtol=1e-9)
    kinematic = KinematicFleet(initial_paths(scenario), speed, fleet.frame)
    assert all(f.speed_now == speed and f.speed_excess == 0.0 for f in kinematic.followers)
