"""The log layer's error family (under firmware_model.errors.VstbError)."""

from __future__ import annotations

from firmware_model.errors import VstbError


class LogError(VstbError):
    """Recording or reviewing a run's MCAP failed; the message says which file and why."""


class LogInputError(LogError, ValueError):
    """A record the log cannot take (unknown topic, bad CAN record, bad option); the message names it."""
