"""The MuJoCo side of mjtestbed: the quadrotor model and the world of N quadrotors."""

import os

# dm_control picks its GL backend when first imported; headless machines have EGL (or Mesa's
# software EGL), not a display for GLFW. setdefault: a user's MUJOCO_GL still wins.
os.environ.setdefault("MUJOCO_GL", "egl")

from mjtestbed.errors import ModelError  # noqa: E402
from mjtestbed.flight.world.arena import Arena  # noqa: E402
from mjtestbed.flight.world.quadrotor import QUADROTOR_XML, SCENE_XML, QuadrotorParams  # noqa: E402
from mjtestbed.flight.world.state import FleetState, RobotState  # noqa: E402
from mjtestbed.flight.world.wind import WindParams  # noqa: E402

__all__ = ["Arena", "FleetState", "ModelError", "QUADROTOR_XML", "SCENE_XML", "QuadrotorParams", "RobotState",
           "WindParams"]
