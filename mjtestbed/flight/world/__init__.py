"""The MuJoCo side of mjtestbed: the quadrotor model and the world of N quadrotors."""

from mjtestbed.errors import ModelError
from mjtestbed.flight.world.arena import Arena
from mjtestbed.flight.world.quadrotor import QUADROTOR_XML, SCENE_XML, QuadrotorParams
from mjtestbed.flight.world.wind import WindParams

__all__ = ["Arena", "ModelError", "QUADROTOR_XML", "SCENE_XML", "QuadrotorParams", "WindParams"]
