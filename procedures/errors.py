"""The procedures' error family, under `firmware_model.errors.VstbError`.

    ProcedureError
    ├── ProcedureFailure (AssertionError)   procedures.api: a step did not see what it expected
    │   ├── CommandOutcomeError, PoseAssertionError, MotionAssertionError
    │   └── WaitTimeout: SimTimeout, WallClockTimeout
    ├── GroundClientError (RuntimeError)    procedures.client: a query got no usable answer
    │   └── AuthorityLostError              held authority lost (keepalives unanswered, or refused)
    ├── MatrixError (ValueError)            procedures.matrix: a matrix that cannot be run
    ├── FrameError (TypeError)              procedures.frames: a point given in the wrong frame
    ├── ProcedureArgumentError (ValueError) a procedure function called outside its domain
    └── WearStudyError (RuntimeError)       procedures.wear: a method could not be run to its end

Not an error: procedures.interrupt.Interrupted (a BaseException, like KeyboardInterrupt) is how a
SIGINT/SIGTERM ends a campaign, so that no `except Exception` in a test step takes it for a failure.

Each class lives beside the code that raises it and keeps its builtin base as a second base, so a
caller that caught AssertionError or ValueError still does; a caller that means "the procedure
could not go on" catches ProcedureError.
"""

from __future__ import annotations

from firmware_model.errors import VstbError


class ProcedureError(VstbError):
    """A procedure step, its matrix or its ground link refused or failed; the message says what and why."""


class ProcedureArgumentError(ProcedureError, ValueError):
    """A procedure function was called with an argument outside its domain (the message names it)."""
