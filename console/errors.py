"""The console's error family: what the console refuses (a malformed command line, a procedure file it
cannot run). Each class keeps its builtin base (ValueError) as a second base."""

from __future__ import annotations

from firmware_model.errors import VstbError


class ConsoleError(VstbError):
    """The console refused something the operator typed or chose; the message says what and why."""
