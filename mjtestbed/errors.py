"""Every exception mjtestbed raises on purpose, in one hierarchy that imports nothing of the project.

    MjtestbedError
      InputError (ValueError)        bad input: the CLI prints one line and exits 2, nothing written
        ScenarioError                a scenario file, a --set override or a scenario flag
        UsageError                   a command-line argument
        RunDirectoryError            a run directory that is missing, not new, or damaged
        ModelError                   an MJCF file that is missing, malformed, or not flyable
        StudyError                   a study spec or a study directory
        RecordingReadError           a .rrd file that cannot be read back
      RenderError (RuntimeError)     offscreen rendering impossible here (no GL)
      FlightFault (RuntimeError)     a physics run cannot go on (crash, non-finite state)
      HealthFault (RuntimeError)     a run broke a health check (runtime/stops.py): it ends failed
      StorageError (OSError)         the disk refused a run's files (full, I/O error): exit 1, one line
    Interrupted (KeyboardInterrupt)  SIGINT, SIGTERM or SIGHUP stopped a run; carries the signal

The modules that raise them import them from here, so a caller can catch a whole class of fault
without importing numba, MuJoCo or casadi (the CLI's error path stays fast).
"""


class MjtestbedError(Exception):
    """Base of every exception mjtestbed raises on purpose."""


class InputError(MjtestbedError, ValueError):
    """Bad input: the message names what is wrong and what is allowed, in one line."""


class ScenarioError(InputError):
    """A scenario (file, --set override or CLI flag) that is not valid; the message names the field."""


class UsageError(InputError):
    """A command-line argument that is not valid."""


class RunDirectoryError(InputError):
    """A run directory that cannot be used: an --out that would overwrite an earlier run or is not a
    directory, or a run directory given to read (render) that is missing, broken or lacks what is asked."""


class ModelError(InputError):
    """An MJCF file is missing, malformed, or not a model mjtestbed can fly.

    The message names the file (or the model element) and, where MuJoCo produced one, MuJoCo's own
    message, so a user can fix the file without a traceback.
    """


class StudyError(InputError):
    """A study spec or study directory that is not valid; the message names the field."""


class RecordingReadError(InputError):
    """An ``.rrd`` file that cannot be read: missing, not an RRD, truncated, or without a recording."""


class RenderError(MjtestbedError, RuntimeError):
    """The offscreen GL context could not be created (an environment problem, not bad input)."""


class FlightFault(MjtestbedError, RuntimeError):
    """A robot crashed or its state stopped being finite: the physics run cannot go on."""



class HealthFault(MjtestbedError, RuntimeError):
    """A run that kept flying but stopped meaning anything (runtime/stops.py): a robot far beyond its
    reference, a non-finite metric, a controller that let its fallback fly. Such a run ends ``failed``,
    never ``completed``: a number from it must not be mistaken for a result."""


class StorageError(MjtestbedError, OSError):
    """The disk refused a run's files (no space, an I/O error) before the run could start.

    Not bad input (exit 1, not 2): the same command succeeds once there is room. An OSError so that
    code catching the original class still does.
    """


class Interrupted(KeyboardInterrupt):
    """A signal that asks a run to stop (SIGINT, SIGTERM, SIGHUP), raised at an iteration boundary.

    A KeyboardInterrupt, so everything that already treats Ctrl-C as "stop, keep the files" treats a
    scheduler's SIGTERM or a closed terminal's SIGHUP the same way; ``signal_number`` decides the exit
    status (128 + the signal's number: 130, 143, 129).
    """

    def __init__(self, signal_number: int = 2, name: str = "SIGINT"):
        super().__init__(name)
        self.signal_number = signal_number
        self.name = name
