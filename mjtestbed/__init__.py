"""mjtestbed: a MuJoCo physics-in-the-loop quadrotor testbed for life-long informative paths."""

__version__ = "0.1.0"
