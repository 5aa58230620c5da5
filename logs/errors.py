"""The log layer's error family (under firmware_model.errors.VstbError)."""

from __future__ import annotations

from firmware_model.errors import VstbError


class LogError(VstbError):
    """Recording or reviewing a run's MCAP failed; the message says which file and why."""
