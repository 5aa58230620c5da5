"""The project's exception root.

Every error the project raises on purpose is a `VstbError`, so a caller that wants "anything this
project refused" catches one class; each layer has its own family below it (python-can's `CanError`
tree is the model):

    VstbError
    ├── FirmwareError        firmware_model: CommandRejected, ArcArgumentError, ConfigError, SensorsError
    ├── WireError            wire: DbcError, EncodeError, BusSpecError, NetnsError, ...
    ├── SimError             vstb_sim
    ├── GatewayError         gateway: StackError, AuthorityError, ...
    ├── LogError             logs: ReviewError
    ├── ProcedureError       procedures: MatrixError, ProcedureFailure, ...
    ├── ConsoleError         console
    └── BenchError           benchmarks

It lives in the bottom layer so every layer may import it. Each family class is defined in its own
layer; classes keep their old builtin base (ValueError, RuntimeError, ...) as a second base, so code
that caught those still works.
"""

from __future__ import annotations

import argparse
import math


class VstbError(Exception):
    """Anything the VSTB project refuses or cannot do, with a message that names what was wrong."""


class FirmwareError(VstbError):
    """The mobility model refused something (a command, an argument)."""


QUOTE_MAX_CHARS = 80
"""A reason quotes at most this much of the input that caused it (issue 16: a 1 MB argument must not
come back in a 1 MB reply)."""


def quote(value: object, limit: int = QUOTE_MAX_CHARS) -> str:
    """`repr(value)` cut to `limit` characters (then "...", and the full length), for error reasons.

    Every layer that names bad input in a reason uses this one helper, so no reply echoes more than
    `limit` characters of what it was sent.
    """
    text = repr(value)
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text)} chars)"


def finite_number(text: str) -> float:
    """The argparse `type` of every number option of every vstb command: a finite float.

    `float()` takes "inf" and "nan", and a NaN then passes every `<= 0` check after it (issue 16: the
    gateway's authority never expired, `vstb sim --duration inf` crashed later); argparse names the
    option with this message and exits 2.
    """
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {quote(text)}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {quote(text)}")
    return value
