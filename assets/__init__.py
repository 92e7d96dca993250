"""The MJCF models (one folder each: model, scene, README with the source of every constant), installed
as package data and found through importlib.resources (mjtestbed/flight/world/quadrotor.py)."""
