"""The planner's small exception hierarchy.

Every error a user can cause or meet derives from :class:`JSnakeError` and
carries a one-paragraph, human-readable message.  The CLI maps
``BadInputError`` (and its subclasses) to exit code 2 and every other
``JSnakeError`` to exit code 1, printing only the message (no traceback).
"""

from __future__ import annotations


class JSnakeError(Exception):
    """Base class of every planner error.  ``exit_code`` is what the CLI returns."""

    exit_code = 1

    def __init__(self, message: str, **diagnostics):
        super().__init__(message)
        self.message = message
        self.diagnostics = diagnostics


class BadInputError(JSnakeError):
    """The user's input (a file, a flag, a port) is wrong; exit code 2."""

    exit_code = 2


class ProblemFileError(BadInputError):
    """A problem file is malformed.  ``file`` and ``field`` name the culprit."""

    def __init__(self, message: str, *, file: str | None = None, field: str | None = None,
                 **diagnostics):
        super().__init__(message, file=file, field=field, **diagnostics)
        self.file = file
        self.field = field


class PlanFileError(BadInputError):
    """A plan file is malformed or from an unsupported format version."""


class InfeasibleProblemError(BadInputError):
    """The problem cannot be solved by this robot (diagnosed before planning).

    ``reasons`` is a list of one-line diagnoses, e.g. "the channel narrows to
    14.2 mm at s = 112 mm, below the 15 mm body".
    """

    def __init__(self, message: str, *, reasons: list[str] | None = None, **diagnostics):
        super().__init__(message, reasons=reasons or [], **diagnostics)
        self.reasons = list(reasons or [])


class SearchFailedError(JSnakeError):
    """The path search ran but found no exact, verified solution in time."""


class SolveFailedError(JSnakeError):
    """An NLP solve failed; diagnostics carry status, iterations and last iterate."""


class InterlockError(JSnakeError):
    """A command schedule violates a safety interlock (bend > 15 deg, moving a jammed FJM, ...)."""


class ExecutionError(JSnakeError):
    """Execution on the board (or emulator) failed; the robot was left in its safe state."""
