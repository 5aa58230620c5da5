"""The gateway's error family (under firmware_model.errors.VstbError)."""

from __future__ import annotations

from firmware_model.errors import VstbError


class GatewayError(VstbError):
    """The gateway or its launcher refused or could not do something (an option, authority, a process)."""
