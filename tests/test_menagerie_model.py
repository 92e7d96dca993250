"""Another quadrotor model: MuJoCo Menagerie's Crazyflie 2 layout (bitcraze_crazyflie_2/cf2.xml) flies.

The project cannot download Menagerie, so the model is written here in its layout: body ``cf2`` with a
bare <freejoint/>, its mass and inertia, a site ``actuation`` at the CoM, a ``body_thrust`` motor and
``x_moment``, ``y_moment``, ``z_moment`` motors with gear -1, RK4 and air density in <option>, a hover
keyframe; boxes instead of its meshes. Its published moment range (+-1e-5 N m) is refused (it is below
what the controllers' rotor model commands); the flyable file widens it to +-0.01 N m.
"""

from __future__ import annotations

import subprocess
import sys
import warnings

import mujoco
import numpy as np
import pytest
from mjtestbed.controllers.base import TrackingReference
from mjtestbed.controllers.nmpc import NMPCController

from mjtestbed.errors import ModelError
from mjtestbed.flight.sim import fly
from mjtestbed.flight.world import Arena, quadrotor

CF2 = """<mujoco model="cf2">
  <option integrator="RK4" density="1.225" viscosity="1.8e-5"/>
  <compiler inertiafromgeom="false" autolimits="true"/>
  <worldbody>
    <body name="cf2" pos="0 0 0.1">
      <freejoint/>
      <inertial pos="0 0 0" mass="0.027" diaginertia="2.3951e-5 2.3951e-5 3.2347e-5"/>
      <geom type="box" size="0.045 0.045 0.012" group="3"/>
      <site name="actuation" type="sphere" size="0.001 0.001 0.001" rgba="1 0 0 1" pos="0 0 0"/>
    </body>
  </worldbody>
  <actuator>
    <motor ctrlrange="0 0.35" gear="0 0 1 0 0 0" site="actuation" name="body_thrust"/>
    <motor ctrllimited="true" ctrlrange="-MOMENT MOMENT" gear="0 0 0 -1 0 0" site="actuation" name="x_moment"/>
    <motor ctrllimited="true" ctrlrange="-MOMENT MOMENT" gear="0 0 0 0 -1 0" site="actuation" name="y_moment"/>
    <motor ctrlrange="-MOMENT MOMENT" gear="0 0 0 0 0 -1" site="actuation" name="z_moment"/>
  </actuator>
  <keyframe>
    <key name="hover" qpos="0 0 0.3 1 0 0 0" ctrl="0.26487 0.0 0.0 0.0"/>
  </keyframe>
</mujoco>
"""
CENTER = np.array([1.0, 1.0, 1.0])


def _write(path, moment="0.01"):
    path.write_text(CF2.replace("MOMENT", moment))
    return path


@pytest.fixture()
def cf2(tmp_path):
    return _write(tmp_path / "cf2.xml")


def test_loads_with_the_models_mass_and_inertia_and_an_imu(cf2):
    arena = Arena(2, model_xml=cf2)
    assert arena.layout == "wrench"
    assert arena.params.mass == pytest.approx(0.027)
    assert np.allclose(arena.params.inertia, [2.3951e-5, 2.3951e-5, 3.2347e-5])
    assert arena.params.thrust_max == pytest.approx(0.35 / 4)
    assert arena.model.sensor("robot_1/body_gyro").id >= 0  # added: the lab profile reads it
    # the arena's option (implicitfast, still air), not the robot file's RK4 and air density
    assert arena.model.opt.integrator == int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST) and arena.model.opt.density == 0


def test_composes_without_attach_conflicts_and_finds_its_meshes_beside_it(tmp_path, monkeypatch):
    """The robot file's own <option> (RK4, air density) gives way to the arena's without a conflict
    warning, and a mesh it names is read relative to the file (meshdir), from any working directory."""
    (tmp_path / "assets").mkdir()
    corners = [(x, y, z) for z in (-0.01, 0.01) for y in (-0.01, 0.01) for x in (-0.01, 0.01)]
    faces = [(1, 3, 2), (2, 3, 4), (5, 6, 7), (6, 8, 7), (1, 2, 5), (2, 6, 5), (3, 7, 4), (4, 7, 8), (1, 5, 3),
             (3, 5, 7), (2, 4, 6), (4, 8, 6)]
    (tmp_path / "assets" / "hull.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in corners)
                                                   + "".join(f"f {a} {b} {c}\n" for a, b, c in faces))
    xml = CF2.replace("MOMENT", "0.01").replace(
        '<compiler inertiafromgeom="false" autolimits="true"/>',
        '<compiler inertiafromgeom="false" autolimits="true" meshdir="assets"/>\n'
        '  <asset><mesh name="hull" file="hull.obj"/></asset>').replace(
        '<geom type="box" size="0.045 0.045 0.012" group="3"/>',
        '<geom type="box" size="0.045 0.045 0.012" group="3"/><geom type="mesh" mesh="hull" group="2" contype="0" '
        'conaffinity="0"/>')
    (tmp_path / "cf2.xml").write_text(xml)
    monkeypatch.chdir(tmp_path / "assets")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        arena = Arena(2, model_xml=tmp_path / "cf2.xml")
    assert arena.model.nmesh == 2 and list(arena.model.mesh_vertnum) == [8, 8]
    assert arena.model.opt.integrator == int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST)


def test_rotor_thrusts_reach_the_model_as_the_allocated_wrench_after_the_lag(cf2):
    arena = Arena(1, model_xml=cf2)
    commands = np.array([[0.07, 0.06, 0.07, 0.065]])
    arena.apply_rotor_thrusts(commands)
    for _ in range(200):  # 0.4 s = 13 motor time constants: the lag has settled
        arena.step(1)
        arena.data.qpos[arena._pos_idx] = CENTER  # hold it in place: only the mapping is under test
        arena.data.qvel[:] = 0.0
    produced = arena.state(0).rotor_thrusts
    assert np.allclose(produced, commands[0], atol=1e-7)
    wrench = arena.params.allocation_matrix() @ produced
    ids = [arena.model.actuator("robot_0/" + name).id for name in quadrotor.WRENCH_ACTUATORS]
    assert np.allclose(arena.data.ctrl[ids], wrench * [1, -1, -1, -1], atol=1e-9)  # Menagerie's gears are -1


def test_hovers_within_5cm_for_3s(cf2):
    arena = Arena(1, model_xml=cf2, initial_positions=[CENTER + [0.02, -0.02, 0.02]])
    controller = NMPCController(arena.params)
    log = fly(arena, controller, lambda t, times: TrackingReference.hover(CENTER, times), 3.0)
    assert not log.crashed and log.time[-1] > 2.99
    assert log.errors().max() < 0.05
    assert log.errors(after=1.5).max() < 0.005


def test_published_moment_range_and_a_missing_file_are_refused(tmp_path):
    with pytest.raises(ModelError, match="x_moment"):
        Arena(1, model_xml=_write(tmp_path / "published.xml", moment="0.00001"))
    for model in (tmp_path / "published.xml", tmp_path / "missing.xml"):
        out = tmp_path / "run"
        result = subprocess.run([sys.executable, "-m", "mjtestbed.cli", "run", "--set", f"world.model={str(model)!r}",
                                 "--out", str(out)], capture_output=True, text=True, timeout=120)
        assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
        assert "model" in result.stderr and not out.exists()


@pytest.mark.slow
def test_a_short_physics_run_with_the_menagerie_layout_completes(cf2, tmp_path):
    from mjtestbed import scenario as scenarios
    from mjtestbed.runtime.assembly import run_scenario

    scenario = scenarios.load(scenarios.default_path(), overrides=[
        f"world.model={str(cf2)!r}", "loop.learning_laps=0.1", "loop.shaping_iterations=20", "loop.settle_periods=0"])
    summary = run_scenario(scenario, tmp_path / "run", progress=False, render=False, record=False)
    assert summary["status"] == "completed", summary["error"]
    assert summary["final"]["tracking_error"] < 0.1
