"""The hardware layer's own small exception hierarchy (no planner import).

Every error carries a one-paragraph, human-readable ``message`` and an
``exit_code`` the CLI returns (2: the user's input or port is wrong, 1: the
execution failed).  ``planner/commands/execute.py`` maps these onto the
planner's classes; ``hw`` itself never imports the planner.
"""

from __future__ import annotations


class HwError(Exception):
    """Base class of every hardware-layer error.  ``exit_code`` is for the CLI (1)."""

    exit_code = 1

    def __init__(self, message: str, **diagnostics):
        super().__init__(message)
        self.message = message
        self.diagnostics = diagnostics


class HwInputError(HwError):
    """Bad user input (a schedule file, a flag, a port): exit code 2."""

    exit_code = 2


class ScheduleError(HwInputError):
    """A command or schedule is malformed.  ``field`` names the culprit, e.g.
    ``schedule[3].axes.fjm5``."""

    def __init__(self, message: str, *, field: str | None = None, **diagnostics):
        super().__init__(message, field=field, **diagnostics)
        self.field = field


class InterlockViolation(ScheduleError):
    """A command would break a safety interlock (bend > limit, moving a jammed FJM,
    travel or speed limit).  Raised by :func:`hw.commands.check_schedule`."""


class PortError(HwInputError):
    """The serial port is missing, dead or is not a JammingSnake board: exit code 2."""

    def __init__(self, message: str, *, port: str | None = None, **diagnostics):
        super().__init__(message, port=port, **diagnostics)
        self.port = port


class ProtocolError(HwError):
    """The board sent something that violates the protocol (wrong version, garbage)."""


class LinkLostError(HwError):
    """The board stopped answering (cable pulled, board hung).  The board's own
    watchdog puts the robot in its safe state within 500 ms."""


class BoardRejectedError(HwError):
    """The board refused a command (NAK): interlock, limit, fault latched, ...

    ``reason`` is the protocol's NAK reason name, ``index`` the schedule index.
    """

    def __init__(self, message: str, *, reason: str | None = None, index: int | None = None,
                 **diagnostics):
        super().__init__(message, reason=reason, index=index, **diagnostics)
        self.reason = reason
        self.index = index


class BoardResetError(HwError):
    """The board was reset (its boot id changed) during or between runs; positions
    must be re-homed or explicitly accepted (``--accept-reset``)."""


class JournalError(HwError):
    """An execution journal is unreadable, belongs to another schedule, or is
    inconsistent with the board."""

    exit_code = 2


class AbortedError(HwError):
    """Execution was interrupted (Ctrl-C or a fault); the robot was put in its safe
    state (motors stopped, every FJM jammed)."""
