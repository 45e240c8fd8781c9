"""Errors of a run (see the tree in `bus.errors`).

A run's error stays an object until the command line: `RunFailed` carries the run's
result and its cause, and its exit code comes from the cause, not from a message text.
"""

from __future__ import annotations

import signal
from typing import TYPE_CHECKING

from bus.errors import RailbrakeError

if TYPE_CHECKING:
    from hil.harness.lifecycle import BusRun
    from hil.results.trace import Trace


class RunError(RailbrakeError, RuntimeError):
    """A run stopped before its end."""


def raise_terminated(signum: int, frame: object) -> None:
    """The SIGTERM handler `hil` installs while a command runs: the run stops as on
    Ctrl-C (a KeyboardInterrupt that carries the signal's name), keeps its capture and
    writes what it recorded, and the command exits 130."""
    del frame
    raise KeyboardInterrupt(signal.Signals(signum).name)


class RunawayError(RunError):
    """The simulated train left the physical range: a state is non-finite or runs away.

    Raised by the reference harness at the first step that does; `trace` holds the rows
    up to that step (all finite). A sweep counts such a point as `unstable`.
    """

    def __init__(self, t: float, carriage: int, cause: str, trace: Trace | None = None) -> None:
        super().__init__(f"runaway at t = {t:.6g} s, carriage {carriage}: {cause}")
        self.t, self.carriage, self.cause, self.trace = t, carriage, cause, trace

    def __reduce__(self):  # picklable across processes (the trace stays behind)
        return (type(self), (self.t, self.carriage, self.cause))


class RunFailed(RunError):
    """A bus run stopped on an error; `run` holds everything it recorded until then."""

    def __init__(self, cause: BaseException, run: BusRun) -> None:
        super().__init__(describe(cause))
        self.cause = cause
        self.run = run
        self.exit_code = 130 if isinstance(cause, KeyboardInterrupt) else 1  # and SIGTERM


def describe(cause: BaseException) -> str:
    """The one-line reason a run reports for `cause`."""
    if isinstance(cause, KeyboardInterrupt):
        signame = cause.args[0] if cause.args and str(cause.args[0]).startswith("SIG") else ""
        return f"interrupted ({signame or 'Ctrl-C'})"
    return str(cause) or type(cause).__name__
