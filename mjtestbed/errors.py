"""The exceptions that mean "bad input" (exit status 2, one line, no traceback) gathered in one place."""

from mjtestbed.rundir import RunDirectoryError
from mjtestbed.scenario import ScenarioError
from mjtestbed.study.spec import StudyError
from mjtestbed.flight.world.errors import ModelError

INPUT_ERRORS: tuple[type[Exception], ...] = (ScenarioError, RunDirectoryError, ModelError, StudyError)
