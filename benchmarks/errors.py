"""The benchmarks' error (under firmware_model.errors.VstbError); the family has one member."""

from __future__ import annotations

from firmware_model.errors import VstbError


class BenchError(VstbError, RuntimeError):
    """A benchmark could not be run or gave an impossible result; the message says which and why."""
