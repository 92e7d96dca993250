"""Errors raised by the MuJoCo side of mjtestbed."""


class ModelError(ValueError):
    """An MJCF file is missing, malformed, or not a model mjtestbed can fly.

    The message names the file (or the model element) and, where MuJoCo produced one, MuJoCo's own
    message, so a user can fix the file without a traceback.
    """
