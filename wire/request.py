"""The one parser of JSON requests that arrive on zenoh (queries and samples), for every part.

A payload is at most MAX_REQUEST_BYTES of UTF-8 text holding one JSON object. Anything else raises
RequestError (a ValueError) whose message says what was wrong, so the handler can answer
`{"status": "rejected", "reason"}` and go on. Every zenoh request of every part (vstb/cmd, authority,
panic, reset, advance, status, sim/control, and the samples the gateway logs) goes through
`parse_request`, so the size cap holds everywhere. Reasons quote input with `quote` (at most
QUOTE_MAX_CHARS characters of it).
"""

from __future__ import annotations

import json
from typing import Any

from firmware_model.errors import quote
from wire.errors import WireError

__all__ = ["MAX_REQUEST_BYTES", "RequestError", "parse_request", "quote"]

MAX_REQUEST_BYTES = 65536


class RequestError(WireError, ValueError):
    """A request payload that is not one JSON object of UTF-8 text within the size bound."""


def parse_request(payload: Any, *, allow_empty: bool = False) -> dict[str, Any]:
    """The JSON object in a zenoh payload (ZBytes, bytes or str); RequestError naming what is wrong.

    With `allow_empty`, no payload (or only whitespace) is the empty object.
    """
    if payload is None:
        if allow_empty:
            return {}
        raise RequestError("empty request: send a JSON object")
    if isinstance(payload, str):
        raw = payload.encode("utf-8")
    else:
        raw = bytes(payload.to_bytes()) if hasattr(payload, "to_bytes") else bytes(payload)
    if len(raw) > MAX_REQUEST_BYTES:
        raise RequestError(f"request is {len(raw)} bytes; at most {MAX_REQUEST_BYTES} are accepted")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RequestError(f"request is not UTF-8 ({exc.reason} at byte {exc.start})") from None
    if allow_empty and not text.strip():
        return {}
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RequestError(f"request is not JSON ({exc.msg} at char {exc.pos}): {quote(text)}") from None
    except RecursionError:
        raise RequestError("request JSON nests too deeply") from None
    except ValueError as exc:  # an integer past Python's digit limit for conversion
        raise RequestError(f"request has a number that cannot be read ({exc})") from None
    if not isinstance(obj, dict):
        raise RequestError(f"request must be a JSON object, got {type(obj).__name__}")
    return obj
