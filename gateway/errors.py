"""The gateway's error family (under firmware_model.errors.VstbError)."""

from __future__ import annotations

from firmware_model.errors import VstbError


class GatewayError(VstbError):
    """The gateway or its launcher refused or could not do something (an option, authority, a process)."""


class GatewayInputError(GatewayError, ValueError):
    """A value the gateway cannot use (a config field, a request field); the message names it."""
