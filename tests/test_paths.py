"""Closed paths, the zig-zag initial paths and the path follower."""

import math

import numpy as np
import pytest
from paper_claims import path_distances

from mjtestbed.planning.field import grid_centres
from mjtestbed.planning.paths import (
    FollowerStack,
    PathFollower,
    resample_closed,
    sample_followers,
    sample_followers_scaled,
    segment_lengths,
    zigzag_paths,
)


@pytest.mark.parametrize("n_robots", [1, 2, 4])
def test_zigzag_paths_traverse_most_of_q(n_robots):
    paths = zigzag_paths(n_robots, 44)
    assert len(paths) == n_robots and all(p.shape == (44, 2) for p in paths)
    assert all(np.all((p >= 0) & (p <= 1)) for p in paths)
    near = path_distances(grid_centres(20), paths) <= 0.12
    assert near.mean() > 0.9  # "between both robots, most of the environment is initially traversed"


def test_resample_spacing_is_uniform_in_arc_length():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    points = resample_closed(square, 8)
    assert np.allclose(segment_lengths(points), 0.5)


def test_follower_advances_at_each_segment_speed():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    follower = PathFollower(square, np.array([1.0, 2.0, 0.5, 1.0]))
    follower.advance(1.25)  # 1 s for segment 0, then 0.25 s at speed 2
    assert follower.position == pytest.approx([1.0, 0.5])
    follower.advance(0.25 + 2.0 + 1.0)  # the rest of segment 1, all of 2 and 3: back at the start
    assert follower.position == pytest.approx([0.0, 0.0], abs=1e-12)
    assert follower.laps == pytest.approx(1.0)
    assert follower.distance_travelled == pytest.approx(4.0)


def test_sample_does_not_move_the_follower_and_matches_advance():
    path = zigzag_paths(1, 20)[0]
    follower = PathFollower(path, np.linspace(0.1, 0.5, 20))
    follower.advance(0.37)
    before = follower.position.copy()
    sample = follower.sample(np.array([0.0, 0.5, 3.0]))
    assert np.array_equal(follower.position, before)
    twin = PathFollower(path, np.linspace(0.1, 0.5, 20))
    twin.advance(0.37 + 3.0)
    assert sample.position[2] == pytest.approx(twin.position)
    speed_at = PathFollower(path, np.linspace(0.1, 0.5, 20))
    speed_at.advance(0.37 + 0.5)
    assert np.linalg.norm(sample.velocity[1]) == pytest.approx(speed_at.speeds[speed_at.segment])


def test_moving_the_path_moves_the_reference_continuously():
    path = zigzag_paths(1, 20)[0]
    follower = PathFollower(path, 0.3)
    follower.advance(1.0)
    before = follower.position.copy()
    shift = np.array([0.01, -0.02])
    follower.set_path(path + shift)
    assert follower.position == pytest.approx(before + shift)  # moves with its segment, no jump
    with pytest.raises(ValueError, match="shape"):
        follower.set_path(path[:-1])


def test_stepwise_advance_agrees_with_one_vectorised_sample():
    """advance() walks segment by segment; sample() lays out whole laps: two independent ways."""
    rng = np.random.default_rng(5)
    path = rng.uniform(0, 1, size=(9, 2))
    path[4] = path[3]  # a zero-length segment is passed in no time
    speeds = rng.uniform(0.05, 0.5, size=9)
    follower, reference = PathFollower(path, speeds), PathFollower(path, speeds)
    steps = rng.uniform(0.0, 0.3, size=400)
    for dt in steps:
        follower.advance(dt)
    sample = reference.sample(np.array([steps.sum()]))
    assert follower.position == pytest.approx(sample.position[0], abs=1e-9)
    lengths = segment_lengths(path)
    laps, remainder = divmod(follower.segments_completed, len(path))
    travelled = laps * lengths.sum() + lengths[:remainder].sum() + follower.fraction * lengths[follower.segment]
    assert follower.distance_travelled == pytest.approx(travelled, rel=1e-9)
    assert follower.segments_completed > 2 * len(path)  # the walk went round more than twice
    with pytest.raises(ValueError, match="dt"):
        follower.advance(-0.1)


def test_reference_from_path_equals_the_checked_construction():
    """reference_from_path builds its TrackingReference without the constructor's checks: the same
    arrays as the checked construction, finite, of the documented shapes."""
    from mjtestbed.controllers.base import TrackingReference

    from mjtestbed.flight.fleet import reference_from_path
    from mjtestbed.flight.frames import WorldFrame

    frame = WorldFrame(2.0, 1.0)
    follower = PathFollower(zigzag_paths(1, 12)[0], 0.3)
    follower.advance(1.7)
    times = np.arange(11) * 0.08
    fast = reference_from_path(follower, times, frame=frame)
    sample = follower.sample(times)
    checked = TrackingReference(times, frame.to_world(sample.position),
                                np.column_stack([frame.scale * sample.velocity, np.zeros(len(times))]))
    for name in ("times", "position", "velocity"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(checked, name))
        assert np.isfinite(getattr(fast, name)).all()
    assert fast.acceleration is None and fast.yaw is None and len(fast) == 11


def _fleet_of_followers(seed: int, n_robots: int = 5) -> list[PathFollower]:
    """Followers in every state sample_followers must handle: mid-segment, on a waypoint, blends under
    way (one about to end), one without a blend, per-segment speeds, a zero-length segment."""
    rng = np.random.default_rng(seed)
    followers = []
    for r, path in enumerate(zigzag_paths(n_robots, 12)):
        path = path.copy()
        if r == 1:
            path[4] = path[3]  # a zero-length segment: it lasts no time, it is never the answer
        follower = PathFollower(path, 0.2 + 0.2 * rng.random(len(path)), speed_limit=0.5)
        follower.advance(rng.random() * 7.0)
        if r != 3:  # robot 3 flies without a blend, the others are blending in a new path
            follower.set_path(path + 0.02 * rng.standard_normal(path.shape), blend=0.1 + 0.3 * rng.random())
            follower.advance(rng.random() * 0.15)
        followers.append(follower)
    followers[4].segment, followers[4].fraction = 6, 0.0  # exactly on a waypoint
    return followers


@pytest.mark.parametrize("seed", range(6))
def test_batched_sampling_equals_each_followers_own(seed):
    """sample_followers (the fleet's one call per control period, a compiled kernel) gives every
    follower's own `sample` exactly, bit for bit, over a horizon longer than a blend and a lap."""
    from mjtestbed.flight.fleet import reference_from_path, references_from_paths
    from mjtestbed.flight.frames import WorldFrame

    followers = _fleet_of_followers(seed)
    times = np.concatenate([np.arange(11) * 0.08, [3.3, 9.0, 40.0]])
    position, velocity = sample_followers(followers, times)
    assert position.shape == velocity.shape == (len(followers), len(times), 2)
    for r, follower in enumerate(followers):
        own = follower.sample(times)
        assert np.array_equal(position[r], own.position) and np.array_equal(velocity[r], own.velocity)
    frame = WorldFrame(2.0, 1.3)
    fleet = references_from_paths(followers, times, frame=frame)
    for r, follower in enumerate(followers):  # and in metres: the per-robot reference_from_path
        one = reference_from_path(follower, times, frame=frame)
        assert np.array_equal(fleet[r].position, one.position) and np.array_equal(fleet[r].velocity, one.velocity)
    # followers of different segment counts, or a path of zero length: one by one, still equal
    mixed = [followers[0], PathFollower(zigzag_paths(1, 7)[0], 0.3), PathFollower(np.zeros((3, 2)), 0.3)]
    position, velocity = sample_followers(mixed, times)
    for r, follower in enumerate(mixed):
        assert np.array_equal(position[r], follower.sample(times).position)
        assert np.array_equal(velocity[r], follower.sample(times).velocity)


def _plain_timetable(follower: PathFollower):
    """PathFollower's timetable from numpy expressions: vectors, lengths, speeds flown (capped at
    speed_limit - deformation_speed mid-blend), durations, start times (cumsum), velocities."""
    vectors = np.roll(follower.waypoints, -1, axis=0) - follower.waypoints
    lengths = np.hypot(vectors[:, 0], vectors[:, 1])
    flown = follower.speeds
    if follower._blend is not None and np.isfinite(follower.speed_limit):
        flown = np.minimum(follower.speeds, follower.speed_limit - follower.deformation_speed)
    durations = lengths / flown
    clock = np.concatenate([[0.0], np.cumsum(durations)])
    velocities = vectors / np.where(lengths > 0, lengths, 1.0)[:, None] * flown[:, None]
    return vectors, lengths, flown, durations, clock, velocities


@pytest.mark.parametrize("seed", range(4))
def test_compiled_timetable_equals_the_numpy_expressions(seed):
    """The timetable (rebuilt every control period while a blend moves the waypoints, in one compiled
    pass) equals the plain numpy expressions bit for bit: scales from 1e-6 to 1e3, a zero-length
    segment, blends with and without a speed limit, and the blend's end (the cap lifted)."""
    rng = np.random.default_rng(seed)
    for trial in range(60):
        n = int(rng.integers(3, 50))
        waypoints = rng.random((n, 2)) * rng.choice([1e-6, 1.0, 1e3])
        waypoints[1] = waypoints[0] if trial % 5 == 0 else waypoints[1]
        follower = PathFollower(waypoints, 0.01 + rng.random(n), speed_limit=rng.choice([np.inf, 0.4]))
        if trial % 2:
            follower.set_path(waypoints + 0.01 * rng.standard_normal(waypoints.shape), blend=0.2)
            follower.advance(0.05)  # mid-blend
        for _ in range(2):
            compiled = (follower._vectors, follower._lengths, follower.flown_speeds, follower._durations,
                        follower._clock, follower._velocities)
            for got, want in zip(compiled, _plain_timetable(follower)):
                assert np.array_equal(got, want)
            follower.advance(1.0)  # past the blend's end: the speeds asked for are flown again


def test_blend_duration_and_deformation_speed_are_the_largest_norm_step_exactly():
    """set_path's largest waypoint step (sqrt of the largest squared norm) is np.linalg.norm's largest,
    to the bit: the blend's duration and deformation speed as the plain formulation gives them."""
    rng = np.random.default_rng(6)
    for trial in range(300):
        waypoints = rng.uniform(0.0, 1.0, (12, 2))
        follower = PathFollower(waypoints, 0.1, speed_limit=0.25)
        target = waypoints + rng.normal(0.0, 10.0 ** rng.uniform(-8, -1), (12, 2))
        largest = float(np.max(np.linalg.norm(target - waypoints, axis=1), initial=0.0))
        duration = max(0.1, largest / (0.5 * 0.25))
        follower.set_path(target, blend=0.1)
        assert follower._blend[3] == duration and follower.deformation_speed == largest / duration


def plain_position(follower):
    """PathFollower's point in plain floats: start + fraction (end - start) of its segment, coordinate by
    coordinate (the formulation follower_positions' kernel is held to)."""
    x0, y0 = follower.waypoints[follower.segment].tolist()
    x1, y1 = follower.waypoints[(follower.segment + 1) % follower.n_segments].tolist()
    f = follower.fraction
    return np.array([x0 + f * (x1 - x0), y0 + f * (y1 - y0)])


def test_follower_positions_are_each_followers_plain_point_to_the_bit():
    """follower_positions (one compiled pass) and PathFollower.position against plain_position, over
    followers of one and of different segment counts walking and blending along their paths."""
    from mjtestbed.planning.paths import follower_positions

    rng = np.random.default_rng(4)
    for sizes in ([12] * 5, [5, 9, 12]):
        followers = [PathFollower(rng.uniform(0.0, 1.0, (n, 2)), rng.uniform(0.05, 0.3, n), speed_limit=0.4)
                     for n in sizes]
        for k in range(400):
            for f in followers:
                if k % 50 == 0:
                    f.set_path(f.waypoints + rng.normal(0.0, 0.01, f.waypoints.shape), blend=0.3)
                f.advance(float(rng.uniform(0.0, 0.1)))
            plain = np.stack([plain_position(f) for f in followers])
            assert follower_positions(followers).tobytes() == plain.tobytes()
            assert all(f.position.tobytes() == plain_position(f).tobytes() for f in followers)


def plain_walk(follower, dt):
    """A follower's walk along its path over dt s in plain Python floats, segment by segment, counting the
    segments completed (a segment ending exactly at dt is passed): the formulation of paths._advance_kernel.
    Returns (segment, fraction, distance travelled, segments completed) after it, the follower untouched."""
    segment, fraction, remaining = follower.segment, follower.fraction, dt
    travelled, completed = follower.distance_travelled, follower.segments_completed
    if not follower._clock[-1] > 0.0:
        return segment, fraction, travelled, completed  # a path of zero length: the point stays
    lengths, speeds, n = follower._lengths, follower._flown, follower.n_segments
    while True:
        length, speed = float(lengths[segment]), float(speeds[segment])
        left = (1.0 - fraction) * length / speed
        if remaining < left:
            travelled += remaining * speed
            fraction = min(fraction + remaining * speed / length, 1.0)
            break
        remaining -= left
        travelled += (1.0 - fraction) * length
        segment, fraction = (segment + 1) % n, 0.0
        completed += 1
    return segment, fraction, travelled, completed


def test_a_followers_walk_is_the_plain_one_to_the_bit():
    """PathFollower.advance without a blend (the compiled walk on its own row) against the plain walk:
    short steps, steps that cross one or many waypoints, a zero step; and a path of zero length."""
    rng = np.random.default_rng(12)
    for n in (3, 12):
        follower = PathFollower(rng.uniform(0.0, 1.0, (n, 2)), rng.uniform(0.05, 0.3, n))
        crossed = 0
        for k in range(300):
            dt = [0.02, 0.0, 1.3, float(rng.uniform(0.0, 6.0))][k % 4]
            expected = plain_walk(follower, dt)
            follower.advance(dt)
            got = (follower.segment, follower.fraction, follower.distance_travelled, follower.segments_completed)
            assert got == expected and type(got[0]) is int, (n, k)
        crossed += follower.segments_completed
        assert crossed > 3 * n
    still = PathFollower(np.zeros((3, 2)), 0.1)  # zero length: the point stays
    still.advance(1.0)
    assert (still.segment, still.fraction, still.distance_travelled) == (0, 0.0, 0.0)


@pytest.mark.parametrize("seed", range(4))
def test_stack_advance_equals_each_followers_own_advance(seed):
    """FollowerStack.advance (the fleet's one compiled walk per control period, over the points it adopted)
    moves every follower exactly as its own `advance` does, bit for bit: blends under way and ending,
    a zero-length segment, a point on a waypoint, steps that cross waypoints; and sampling the stack
    reads the adopted points (equal to a fresh stack's gather)."""
    mine, twins = _fleet_of_followers(seed), _fleet_of_followers(seed)
    stack = FollowerStack(mine, adopt=True)
    rng = np.random.default_rng(100 + seed)
    times = np.arange(11) * 0.08
    for k in range(60):
        dt = [0.01, 0.0, 0.37, 1.9][k % 4] * rng.random()
        stack.advance(dt)
        for twin in twins:
            twin.advance(dt)
        for f, twin in zip(mine, twins):
            assert (f.segment, f.fraction, f.distance_travelled, f.segments_completed) == \
                (twin.segment, twin.fraction, twin.distance_travelled, twin.segments_completed)
        ours, theirs = stack.sample(times, scale=2.0, height=1.0), sample_followers_scaled(twins, times, scale=2.0, height=1.0)
        assert np.array_equal(ours[0], theirs[0]) and np.array_equal(ours[1], theirs[1])
    assert any(f._blend is None for f in mine) and sum(f.segments_completed for f in mine) > 20
    with pytest.raises(ValueError):
        stack.advance(-1.0)


# --------------------------------------------------------------------------------------------------
# Speed changes under the point, taken up at accel_limit (PathFollower.speed_excess)
# --------------------------------------------------------------------------------------------------
def _plain_excess_flight(speed, excess, accel, t):
    """(distance, excess left) after t s at speed + e(t), e decaying from ``excess`` at ``accel``: the
    exact integral, written out in plain floats."""
    settle = abs(excess) / accel
    if t < settle:
        a = accel if excess > 0.0 else -accel
        return t * (speed + excess - 0.5 * a * t), excess - a * t
    return settle * (speed + 0.5 * excess) + (t - settle) * speed, 0.0


def _plain_excess_exit(speed, excess, accel, distance):
    """The time to fly ``distance`` at speed + e(t): the quadratic's root while e decays, then linear."""
    settle = abs(excess) / accel
    decayed = settle * (speed + 0.5 * excess)
    if distance <= decayed:
        u, a = speed + excess, accel if excess > 0.0 else -accel
        return 2.0 * distance / (u + math.sqrt(max(u * u - 2.0 * a * distance, 0.0)))
    return settle + (distance - decayed) / speed


def plain_excess_walk(follower, dt):
    """plain_walk with the follower's speed excess: flown out (decaying) on its segment, ended at its end.
    Returns (segment, fraction, distance travelled, segments completed, excess)."""
    excess = follower.speed_excess
    if excess == 0.0 or not follower._clock[-1] > 0.0:
        return (*plain_walk(follower, dt), excess)
    segment, fraction = follower.segment, follower.fraction
    length, speed = float(follower._lengths[segment]), float(follower._flown[segment])
    accel, left = follower.accel_limit, (1.0 - fraction) * length
    leaving = _plain_excess_exit(speed, excess, accel, left)
    if dt < leaving:
        covered, excess = _plain_excess_flight(speed, excess, accel, dt)
        return (segment, min(fraction + covered / length, 1.0), follower.distance_travelled + covered,
                follower.segments_completed, excess)
    twin = PathFollower(follower.waypoints, follower.speeds)  # the rest: the plain walk from the next waypoint
    twin._flown, twin._lengths, twin._clock = follower._flown, follower._lengths, follower._clock
    twin.segment, twin.fraction = (segment + 1) % follower.n_segments, 0.0
    twin.distance_travelled = follower.distance_travelled + left
    twin.segments_completed = follower.segments_completed + 1
    return (*plain_walk(twin, dt - leaving), 0.0)


def plain_sample(follower, times):
    """PathFollower.sample in numpy: speeds stepped (accel_limit inf), the point's path time plus each time,
    modulo the period, found in the start times by searchsorted; a finite accel_limit, the plain walk to
    each time and the speed there. A blend moves the point with its segment's ends at its rate, over all the times."""
    times = np.asarray(times, dtype=float)
    clock, durations, n = follower._clock, follower._durations, follower.n_segments
    gain = np.ones(len(times))
    if not clock[-1] > 0.0:
        segment, fraction = np.full(len(times), follower.segment), np.full(len(times), follower.fraction)
    elif follower.accel_limit < np.inf:
        walks = [plain_excess_walk(follower, float(t)) for t in times]
        segment = np.array([w[0] for w in walks])
        fraction = np.array([w[1] for w in walks])
        flown = follower._flown[segment]
        gain = (flown + np.array([w[4] for w in walks])) / flown
    else:
        now = clock[follower.segment] + follower.fraction * durations[follower.segment]
        path_time = np.mod(now + times, clock[-1])
        segment = np.minimum(np.searchsorted(clock, path_time, side="right") - 1, n - 1)
        duration = durations[segment]
        fraction = np.where(duration > 0, (path_time - clock[segment]) / np.where(duration > 0, duration, 1.0), 0.0)
        fraction = np.clip(fraction, 0.0, 1.0)
    position = follower.waypoints[segment] + fraction[:, None] * follower._vectors[segment]
    velocity = follower._velocities[segment] * gain[:, None]
    if follower._blend is not None:
        rate = follower._blend[1]
        under = (1.0 - fraction)[:, None] * rate[segment] + fraction[:, None] * rate[(segment + 1) % n]
        position = position + times[:, None] * under
        velocity = velocity + under
    return position, velocity


def _excess_followers(seed: int, *, blends: bool = True) -> list[PathFollower]:
    """_fleet_of_followers' states with accel_limit finite, each with an excess from new speeds (faster or
    slower), one whose excess has decayed, one on a zero-length segment's path; and a stepped one."""
    rng = np.random.default_rng(50 + seed)
    followers = []
    for r, path in enumerate(zigzag_paths(5, 12)):
        path = path.copy()
        if r == 1:
            path[4] = path[3]
        follower = PathFollower(path, 0.2 + 0.2 * rng.random(len(path)), speed_limit=0.5,
                                accel_limit=np.inf if r == 4 else 0.3 + rng.random())
        follower.advance(rng.random() * 7.0)
        if r != 3 and blends:
            follower.set_path(path + 0.02 * rng.standard_normal(path.shape), blend=0.1 + 0.3 * rng.random())
        follower.set_speeds(0.05 + 0.4 * rng.random(len(path)))
        follower.advance(rng.random() * (2.0 if r == 2 else 0.1))
        followers.append(follower)
    return followers


@pytest.mark.parametrize("seed", range(4))
def test_sample_is_the_plain_formulation_to_the_bit(seed):
    """PathFollower.sample (the compiled kernel on its own row) and the stack's batched sample equal the
    plain formulation bit for bit: speeds stepped and taken up at a finite accel_limit, blends under way,
    a zero-length segment, a point on a waypoint, a path of zero length, a horizon longer than a lap."""
    times = np.concatenate([np.arange(11) * 0.08, [0.013, 3.3, 9.0, 40.0]])
    followers = _fleet_of_followers(seed) + _excess_followers(seed) + [PathFollower(np.zeros((3, 2)), 0.3)]
    assert any(f.speed_excess != 0.0 for f in followers)
    for follower in followers:
        sample = follower.sample(times)
        position, velocity = plain_sample(follower, times)
        assert np.array_equal(sample.position, position) and np.array_equal(sample.velocity, velocity)
    stacked = _excess_followers(seed)
    position, velocity = FollowerStack(stacked, adopt=True).sample(times, scale=1.0, height=0.0)
    for r, follower in enumerate(stacked):
        assert np.array_equal(position[r, :, :2], plain_sample(follower, times)[0])
        assert np.array_equal(velocity[r, :, :2], plain_sample(follower, times)[1])


@pytest.mark.parametrize("seed", range(4))
def test_walk_with_an_excess_is_the_plain_one_to_the_bit(seed):
    """The stack's advance and each follower's own, with speed excesses flown out (new speeds every few
    steps), equal the plain walk bit for bit."""
    mine, twins = _excess_followers(seed, blends=False), _excess_followers(seed, blends=False)
    stack = FollowerStack(mine, adopt=True)
    rng = np.random.default_rng(70 + seed)
    seen = 0
    for k in range(60):
        dt = [0.02, 0.0, 0.37, 1.9][k % 4] * rng.random()
        if k % 5 == 4:
            speeds = [0.05 + 0.4 * rng.random(f.n_segments) for f in mine]
            for f, twin, new in zip(mine, twins, speeds):
                f.set_speeds(new)
                twin.set_speeds(new)
        expected = [plain_excess_walk(f, dt) for f in mine]
        seen += sum(f.speed_excess != 0.0 for f in mine)
        stack.advance(dt)
        for twin in twins:
            twin.advance(dt)
        for f, twin, want in zip(mine, twins, expected):
            assert (f.segment, f.fraction, f.distance_travelled, f.segments_completed, f.speed_excess) == want
            assert (twin.segment, twin.fraction, twin.distance_travelled, twin.segments_completed,
                    twin.speed_excess) == want
    assert seen > 20


def test_a_speed_change_under_the_point_is_taken_up_at_the_accel_limit():
    """New speeds mid-segment: the point keeps its speed and goes to the new one at accel_limit, so the
    reference's velocity is continuous (|dv| <= a dt per step); the distance flown is the exact integral;
    the excess ends at the waypoint (the next segment at its own speed); sample shows all of it ahead."""
    square = np.array([[0, 0], [4, 0], [4, 4], [0, 4]], dtype=float)
    a, dt = 0.5, 0.02
    follower = PathFollower(square, 0.6, accel_limit=a)
    follower.advance(1.0)
    follower.set_speeds(np.array([0.1, 0.3, 0.3, 0.3]))
    assert follower.speed_now == pytest.approx(0.6) and follower.speed_excess == pytest.approx(0.5)
    ahead = follower.sample(np.array([0.0, 0.4, 1.0, 2.0]))
    assert np.hypot(*ahead.velocity.T) == pytest.approx([0.6, 0.4, 0.1, 0.1])  # 0.6 - a t, down to 0.1
    # 1 s at 0.6 - a t until t = 1 (0.35 units), then 0.1: x = 0.6 + 0.35 + 0.1
    assert ahead.position[3] == pytest.approx([0.6 + 0.35 + 0.1, 0.0])
    speeds = []
    for _ in range(100):
        follower.advance(dt)
        speeds.append(follower.speed_now)
    steps = np.abs(np.diff([0.6] + speeds))
    assert steps.max() <= a * dt + 1e-12 and speeds[-1] == pytest.approx(0.1)
    assert follower.position == pytest.approx([0.6 + 0.35 + 0.1, 0.0])
    # a speed-up: at +a until the new speed; then the waypoint: the next segment at its own speed
    follower.set_speeds(np.array([0.9, 0.3, 0.3, 0.3]))
    assert follower.speed_now == pytest.approx(0.1)
    follower.advance(1.0)
    assert follower.speed_now == pytest.approx(0.6) and follower.position[0] == pytest.approx(1.05 + 0.35)
    follower.advance(10.0)
    assert follower.segment == 1 and follower.speed_excess == 0.0 and follower.speed_now == pytest.approx(0.3)
    # stepped (accel_limit inf, the kinematic robots): the new speed at once
    stepped = PathFollower(square, 0.6)
    stepped.advance(1.0)
    stepped.set_speeds(0.1)
    assert stepped.speed_excess == 0.0 and stepped.speed_now == 0.1
    with pytest.raises(ValueError, match="accel_limit"):
        PathFollower(square, 0.6, accel_limit=0.0)


def test_a_cap_below_the_points_speed_is_taken_at_once():
    """The blend's cap bounds the reference's total speed (speed_limit): a cap that falls below the point's
    speed is flown at once, not taken up; lifting it is taken up at accel_limit."""
    square = np.array([[0, 0], [4, 0], [4, 4], [0, 4]], dtype=float)
    follower = PathFollower(square, 0.5, speed_limit=0.5, accel_limit=0.5)
    follower.advance(1.0)
    follower.set_path(square + [[0.0, 0.05], [0.0, 0.05], [0.0, 0.0], [0.0, 0.0]], blend=0.1)  # 0.25 a s over 0.2 s
    assert follower.deformation_speed == pytest.approx(0.25)
    assert follower.speed_now == pytest.approx(0.25) and follower.speed_excess == 0.0
    follower.advance(0.3)  # the blend is over: its cap is lifted at the first advance after it
    follower.advance(0.02)
    assert 0.25 < follower.speed_now < 0.5 and follower.speed_excess < 0.0


def test_a_horizon_shows_a_path_that_keeps_deforming_where_the_point_will_be():
    """A path translated sideways at a constant rate, one blended update per 0.1 s iteration as the
    planner sends them: the follower's samples ahead (past the blend's end too) are where the point
    then is, to rounding; holding the path still at the blend's end (the old horizon) was behind by
    the rate times the time past it."""
    square = np.array([[0, 0], [4, 0], [4, 4], [0, 4]], dtype=float)
    rate, iteration, dt = np.array([0.0, 0.05]), 0.1, 0.02
    follower = PathFollower(square, 0.3)
    shift = np.zeros(2)

    def fly(seconds):  # whole control periods, an update at the start of each iteration
        nonlocal shift
        for _ in range(int(round(seconds / dt))):
            if follower._blend is None or follower._blend[2] >= follower._blend[3]:
                shift = shift + rate * iteration
                follower.set_path(square + shift, blend=iteration)
            follower.advance(dt)

    fly(0.52)  # mid-blend: 0.08 s of this one left
    assert follower._blend is not None and follower._blend[3] - follower._blend[2] == pytest.approx(0.08)
    times = np.array([0.0, 0.04, 0.08, 0.3, 0.62, 0.8])
    predicted = follower.sample(times).position
    actual, flown = [], 0.0
    for t in times:
        fly(t - flown)
        flown = t
        actual.append(follower.position)
    assert np.allclose(predicted, np.array(actual), rtol=0, atol=1e-12)
    held = predicted - np.maximum(times - 0.08, 0.0)[:, None] * rate  # the path held still at the blend's end
    assert np.linalg.norm(np.array(actual)[-1] - held[-1]) > 0.03  # what that horizon missed at 0.8 s
