"""The world of N quadrotors: composition, reset, commands, read-out, wind, crashes, errors."""

import math

import mujoco
import numpy as np
import pytest

from mjtestbed.flight.world import Arena, ModelError, WindParams, quadrotor
from mjtestbed.flight.world.compose import compose
from mjtestbed.flight.world.loading import compile_mjcf
from mjtestbed.flight.world.quadrotor import QUADROTOR_XML, SCENE_XML
from mjtestbed.flight.world.wind import Gusts

MASS = 0.027  # kg, README.md
DRAG = np.array([5.565e-3, 5.565e-3, 6.252e-3])  # N/(m/s), README.md


def warnings(data):
    return {mujoco.mjtWarning(i).name: w.number for i, w in enumerate(data.warning) if w.number}


def noisy_flight(arena, seconds, rng, *, noise=0.004, period=5):
    """Flies `seconds` with hover + noise thrust commands changed every `period` steps; (t, N, 3)."""
    hover = arena.params.hover_thrust
    trajectory = []
    for _ in range(int(round(seconds / arena.physics_dt / period))):
        arena.apply_rotor_thrusts(hover + noise * rng.standard_normal((arena.n_robots, 4)))
        arena.step(period)
        trajectory.append(arena.data.qpos.copy())
    return np.array(trajectory)


@pytest.mark.parametrize("n", range(1, 9))
def test_composition_names_and_independent_bodies(n):
    model = compile_mjcf(compose(n), origin="test")
    p = quadrotor.default_params()
    assert model.nbody == 1 + 2 * n  # world + (attachment frame, quadrotor) per robot
    assert model.nu == 7 * n and model.na == 4 * n and model.nkey == 0
    assert model.njnt == n and np.all(model.jnt_type == mujoco.mjtJoint.mjJNT_FREE)
    for r in range(n):
        body = model.body(f"robot_{r}/quadrotor")
        assert model.body_subtreemass[body.rootid] == pytest.approx(MASS)
        assert model.jnt_bodyid[model.joint(f"robot_{r}/").id] == body.rootid[0]
        for k in range(1, 5):
            assert model.actuator(f"robot_{r}/thrust{k}").trnid[0] == model.site(f"robot_{r}/rotor{k}").id
        assert model.sensor(f"robot_{r}/body_gyro").objid[0] == model.site(f"robot_{r}/imu").id
        q = quadrotor.read_params(model, prefix=f"robot_{r}/")
        np.testing.assert_array_equal(q.rotor_positions, p.rotor_positions)
        assert q.mass == p.mass
    # Each robot is its own tree: no body of one robot is in another's subtree.
    assert len(set(model.body_rootid[1:])) == n


def test_robots_move_independently():
    arena = Arena(8)
    thrusts = np.full((8, 4), arena.params.hover_thrust)
    thrusts[3] += 0.01  # robot 3 climbs
    start = arena.positions().copy()
    arena.apply_rotor_thrusts(thrusts)
    arena.step(250)
    moved = np.linalg.norm(arena.positions() - start, axis=1)
    assert moved[3] > 0.05
    np.testing.assert_allclose(np.delete(moved, 3), 0.0, atol=1e-12)


def test_noisy_flight_in_gusty_wind_for_2s_without_warnings():
    arena = Arena(4, wind=WindParams(mean=[0.5, -0.2, 0.0], gust_std=0.4, gust_time_constant=0.5),
                  rng=np.random.default_rng(1))
    noisy_flight(arena, 2.0, np.random.default_rng(2))
    assert warnings(arena.data) == {}
    assert np.all(np.isfinite(arena.data.qpos)) and np.all(np.isfinite(arena.data.qvel))
    assert arena.time == pytest.approx(2.0)


def test_reset_gives_the_initial_states_at_hover():
    positions = np.array([[0.5, 0.5, 1.0], [1.5, 0.5, 0.8], [1.0, 1.5, 1.2]])
    yaws = np.array([0.0, math.pi / 2, -2.0])
    arena = Arena(3, initial_positions=positions, initial_yaws=yaws)
    noisy_flight(arena, 0.2, np.random.default_rng(0))
    arena.reset()
    assert arena.time == 0.0
    for r, s in enumerate(arena.states()):
        np.testing.assert_array_equal(s.position, positions[r])
        np.testing.assert_allclose(s.quaternion, [math.cos(yaws[r] / 2), 0, 0, math.sin(yaws[r] / 2)])
        np.testing.assert_array_equal(s.velocity, 0.0)
        np.testing.assert_array_equal(s.rotor_thrusts, arena.params.hover_thrust)
        # rotation_matrix agrees with MuJoCo's own.
        xmat = arena.data.xmat[arena.model.body(f"robot_{r}/quadrotor").id].reshape(3, 3)
        np.testing.assert_allclose(s.rotation_matrix(), xmat, atol=1e-12)
    # At hover, in still air, nobody moves.
    arena.step(500)
    np.testing.assert_allclose(arena.positions(), positions, atol=1e-9)


def test_default_positions_are_inside_the_arena_at_1m():
    for size in (2.0, 3.0):
        p = Arena(5, arena_size=size).positions()
        assert np.all((p[:, :2] > 0) & (p[:, :2] < size))
        np.testing.assert_allclose(p[:, 2], 1.0)
        assert np.min(np.linalg.norm(p[:, None] - p[None], axis=2) + 9 * np.eye(5)) > 0.3


def test_state_frames_world_velocity_and_body_rates():
    arena = Arena(1, initial_yaws=[math.pi / 2])  # body x = world y
    h = arena.params.hover_thrust
    arena.apply_rotor_thrusts(h + 0.002 * np.array([[-1, -1, 1, 1]]))  # roll right (+x body)
    arena.step(25)
    s = arena.state(0)
    assert s.body_rates[0] > 0.1
    np.testing.assert_allclose(s.body_rates[1:], 0.0, atol=1e-9)
    # The world angular velocity is R omega_body: along world +y.
    np.testing.assert_allclose(s.rotation_matrix() @ s.body_rates, [0, s.body_rates[0], 0], atol=1e-9)
    # Rolling right (about body x = world y) tilts the thrust toward body -y = world +x.
    arena.step(100)
    s = arena.state(0)
    assert s.velocity[0] > 0 and abs(s.velocity[1]) < 1e-9
    np.testing.assert_array_equal(s.velocity, arena.data.qvel[:3])


def test_fleet_state_is_every_robots_state():
    arena = Arena(3)
    thrusts = arena.params.hover_thrust + 0.002 * np.array([[-1, -1, 1, 1], [1, -1, 1, -1], [0, 0, 0, 0]])
    arena.apply_rotor_thrusts(thrusts)
    arena.step(30)
    fleet = arena.fleet_state()
    assert len(fleet) == 3
    for r in range(3):
        for name in ("position", "velocity", "quaternion", "body_rates", "rotor_thrusts"):
            np.testing.assert_array_equal(getattr(fleet.robot(r), name), getattr(arena.state(r), name))
            np.testing.assert_array_equal(getattr(fleet, name)[r], getattr(arena.state(r), name))


def test_commands_are_clipped_and_checked():
    arena = Arena(2)
    p = arena.params
    arena.apply_rotor_thrusts(np.array([[-1.0, 0.0, 0.05, 9.0], [0.1, 0.1, 0.1, 0.1]]))
    np.testing.assert_allclose(arena.rotor_commands()[0], [p.thrust_min, 0.0, 0.05, p.thrust_max])
    with pytest.raises(ValueError, match="shape"):
        arena.apply_rotor_thrusts(np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        arena.apply_rotor_thrusts(np.full((2, 4), np.nan))


@pytest.mark.parametrize("kwargs, field", [
    (dict(n_robots=0), "n_robots"),
    (dict(n_robots=2, initial_positions=np.zeros((3, 3))), "initial_positions"),
    (dict(n_robots=2, initial_yaws=[0.0]), "initial_yaws"),
    (dict(n_robots=1, physics_dt=0.0), "physics_dt"),
    (dict(n_robots=1, arena_size=-2.0), "arena_size"),
])
def test_bad_arguments_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Arena(**kwargs)


def test_bad_wind_names_the_field():
    with pytest.raises(ValueError, match="gust_std"):
        WindParams(gust_std=-1.0)
    with pytest.raises(ValueError, match="mean"):
        WindParams(mean=[1.0, 2.0])


def test_same_seed_same_trajectory_in_gusty_wind():
    def run(seed):
        wind = WindParams(mean=[0.3, 0.0, 0.0], gust_std=0.5, gust_time_constant=0.3)
        arena = Arena(3, wind=wind, rng=np.random.default_rng(seed))
        return noisy_flight(arena, 1.0, np.random.default_rng(99))
    first, again, other = run(7), run(7), run(8)
    assert np.array_equal(first, again)
    assert np.abs(first - other).max() > 1e-4  # the gusts matter: another seed, another flight


def test_steady_wind_pushes_with_the_drag_force():
    w = np.array([1.0, -2.0, 0.5])
    arena = Arena(2, initial_yaws=[0.0, math.pi / 2], wind=WindParams(mean=w))
    mujoco.mj_forward(arena.model, arena.data)
    for r in range(2):
        R = arena.state(r).rotation_matrix()
        # at rest: F = R D R^T (w - 0); the step's acceleration, the drag taken implicitly as implicitfast
        # did with the drag actuators: scaled by m / (m + dt b_i) along body axis i (flight/world/forces.py)
        expected = R @ ((1.0 - arena._forces.implicit) * DRAG * (R.T @ w)) / MASS
        dof = arena.model.joint(f"robot_{r}/").dofadr[0]
        np.testing.assert_allclose(arena.data.qacc[dof:dof + 3], expected, rtol=1e-9, atol=1e-12)
    # Yawed 90 degrees, world x wind is along body -y: the same coefficient, so the same push.
    np.testing.assert_allclose(arena.data.qacc[0:3], arena.data.qacc[6:9], atol=1e-12)


def test_gusts_are_ornstein_uhlenbeck():
    params = WindParams(mean=[1.0, 0.0, 0.0], gust_std=0.5, gust_time_constant=0.2)
    dt, lag = 0.01, 20  # lag = one time constant
    gusts = Gusts(params, 400, dt, np.random.default_rng(3))
    gusts.reset()
    samples = []
    for _ in range(300):
        samples.append(gusts.velocities() - params.mean)
        gusts.advance()
    g = np.array(samples)  # (t, robots, 3)
    assert g.std() == pytest.approx(0.5, rel=0.03)  # stationary from the first sample
    corr = np.mean(g[:-lag] * g[lag:]) / np.mean(g * g)
    assert corr == pytest.approx(math.exp(-1), abs=0.03)
    np.testing.assert_allclose(g.mean(axis=(0, 1)), 0.0, atol=0.02)


def test_crash_detection_floor_flip_and_nan():
    arena = Arena(3, initial_positions=[[0.5, 0.5, 0.3], [1.5, 0.5, 1.0], [1.0, 1.5, 1.0]])
    assert not arena.crashed().any()
    thrusts = np.full((3, 4), arena.params.hover_thrust)
    thrusts[0] = 0.0  # robot 0 drops 0.3 m: about 0.25 s
    arena.apply_rotor_thrusts(thrusts)
    arena.step(200)
    np.testing.assert_array_equal(arena.crashed(), [True, False, False])
    # Upside down (rolled by pi) is a crash even in mid-air.
    dof = arena.model.joint("robot_1/").qposadr[0]
    arena.data.qpos[dof + 3:dof + 7] = [0.0, 1.0, 0.0, 0.0]
    mujoco.mj_forward(arena.model, arena.data)
    np.testing.assert_array_equal(arena.crashed(), [True, True, False])
    arena.data.qvel[arena.model.joint("robot_2/").dofadr[0]] = np.nan
    assert arena.crashed()[2]
    # Stepping a NaN state makes MuJoCo reset the whole simulation: every flight is lost.
    arena.step(1)
    assert np.all(np.isfinite(arena.data.qvel))
    assert arena.crashed().all()
    arena.reset()
    assert not arena.crashed().any()


def plain_state_faults(arena):
    """Arena.crashed's per-robot part in numpy: a non-finite position, quaternion or velocity, or upside
    down (R[2, 2] = 1 - 2 (x^2 + y^2) < 0): the reference of the compiled arena._state_faults."""
    d = arena.data
    q = d.qpos[arena._quat_idx]
    finite = (np.isfinite(d.qpos[arena._pos_idx]).all(axis=1) & np.isfinite(q).all(axis=1)
              & np.isfinite(d.qvel[arena._vel_idx]).all(axis=1))
    return ~finite | (1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2) < 0)


def test_compiled_state_faults_are_the_numpy_formulation():
    """arena._state_faults against plain_state_faults on random states: tilts either side of the
    horizon (and exactly on it), NaN and inf in each part of a robot's state."""
    from mjtestbed.flight.world.arena import _state_faults

    arena = Arena(6)
    rng = np.random.default_rng(8)
    seen = set()
    for trial in range(400):
        arena.data.qpos[:] = rng.normal(size=arena.model.nq)
        arena.data.qvel[:] = rng.normal(size=arena.model.nv)
        r = trial % 6
        part = [arena._pos_idx, arena._quat_idx, arena._vel_idx][trial % 3][r]
        where = arena.data.qvel if trial % 3 == 2 else arena.data.qpos
        if trial % 4 == 0:
            where[rng.choice(part)] = [np.nan, np.inf, -np.inf][trial % 5 % 3]
        if trial % 7 == 0:  # on the horizon: x^2 + y^2 = 1/2 exactly
            arena.data.qpos[arena._quat_idx[(r + 1) % 6]] = [0.5, 0.5, 0.5, 0.5]
        out = np.empty(6, dtype=bool)
        _state_faults(arena.data.qpos, arena.data.qvel, arena._pos_idx, arena._quat_idx, arena._vel_idx, out)
        plain = plain_state_faults(arena)
        np.testing.assert_array_equal(out, plain)
        seen.update(plain.tolist())
    assert seen == {True, False}


def test_arena_size_scales_floor_and_cameras():
    for size in (2.0, 4.0):
        model = Arena(1, arena_size=size).model
        floor = model.geom("floor")
        np.testing.assert_allclose(floor.pos[:2], [size / 2, size / 2])
        assert floor.size[0] >= size / 2 and floor.size[1] >= size / 2  # covers [0, size]^2
        top = model.cam("top")
        np.testing.assert_allclose(top.pos[:2], [size / 2, size / 2])
        # The top camera is orthographic and sees the whole arena: its fovy (a height, m) covers the
        # side, with a margin under 10 % either side.
        assert model.cam_projection[top.id] == mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC
        assert size <= model.cam_fovy[top.id] <= 1.2 * size
        assert model.cam("perspective").id >= 0
        assert model.vis.global_.offwidth >= 1280 and model.vis.global_.offheight >= 960


def test_physics_dt_is_the_model_timestep():
    assert Arena(1, physics_dt=0.001).model.opt.timestep == 0.001


def test_missing_or_malformed_robot_file_is_a_model_error(tmp_path):
    with pytest.raises(ModelError, match="missing.xml"):
        compose(2, quadrotor_xml=tmp_path / "missing.xml")
    bad = tmp_path / "broken.xml"
    bad.write_text(QUADROTOR_XML.read_text().replace("</worldbody>", "</worldbdy>"))
    with pytest.raises(ModelError, match="broken.xml"):
        compose(2, quadrotor_xml=bad)
    bad_scene = tmp_path / "scene.xml"
    bad_scene.write_text(SCENE_XML.read_text().replace('type="plane"', 'type="plain"'))
    with pytest.raises(ModelError, match="scene.xml.*plain"):
        compose(1, scene_xml=bad_scene)


def test_top_camera_renders_the_robots():
    arena = Arena(2, initial_positions=[[0.5, 1.0, 1.0], [1.5, 1.0, 1.0]])
    with mujoco.Renderer(arena.model, height=240, width=320) as renderer:
        renderer.update_scene(arena.data, camera="top")
        image = renderer.render()
        arena.data.qpos[arena.model.joint("robot_0/").qposadr[0]] = 5.0  # fly robot 0 out of view
        mujoco.mj_forward(arena.model, arena.data)
        renderer.update_scene(arena.data, camera="top")
        moved = renderer.render()
    assert image.shape == (240, 320, 3) and image.std() > 5  # a textured floor, not a blank frame
    changed = np.any(image != moved, axis=2)
    ys, xs = np.nonzero(changed)
    assert changed.sum() > 20
    # Robot 0 was at x = 0.5 m: the left half of the image (image right = world +x).
    assert xs.mean() < 160


@pytest.mark.parametrize("warning", ["mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC"])
def test_a_diverged_simulation_counts_every_robot_crashed_until_reset(warning):
    """Arena.crashed reads MuJoCo's warning counts through a view kept from the start: a count of a
    diverged state (MuJoCo reset the simulation) set later is seen, and reset clears it."""
    arena = Arena(3, physics_dt=0.002)
    arena.reset()
    arena.step(2)
    assert not arena.crashed().any()
    arena.data.warning[int(getattr(mujoco.mjtWarning, warning))].number = 1
    assert arena.crashed().all()
    arena.reset()
    assert not arena.crashed().any()
