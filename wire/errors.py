"""The wire layer's error family (under firmware_model.errors.VstbError)."""

from __future__ import annotations

from firmware_model.errors import VstbError


class WireError(VstbError):
    """The wire layer's family: the DBC, frames, buses, namespaces, the IMU link, zenoh, requests."""
