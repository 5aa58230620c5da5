"""The emulator's error family (under firmware_model.errors.VstbError)."""

from __future__ import annotations

from firmware_model.errors import VstbError


class SimError(VstbError):
    """The emulator refused or could not do something (an option, a request, a plant)."""


class SimInputError(SimError, ValueError):
    """A value the emulator cannot use (a config field, a fault or terrain spec, a control request)."""
