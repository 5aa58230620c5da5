"""wire.request.parse_request: the one parser of zenoh JSON requests (gateway and emulator)."""

from __future__ import annotations

import pytest

from wire.errors import WireError
from wire.request import MAX_REQUEST_BYTES, RequestError, parse_request


def test_a_json_object_comes_back_as_a_dict() -> None:
    assert parse_request(b'{"action": "state", "x": 1.5}') == {"action": "state", "x": 1.5}
    assert parse_request('{"client": "tc"}') == {"client": "tc"}


def test_an_empty_payload_is_the_empty_object_only_where_allowed() -> None:
    assert parse_request(None, allow_empty=True) == {}
    assert parse_request(b"  \n", allow_empty=True) == {}
    with pytest.raises(RequestError, match="empty request"):
        parse_request(None)
    with pytest.raises(RequestError, match="not JSON"):
        parse_request(b"")


@pytest.mark.parametrize(
    ("payload", "needle"),
    [
        (b"\xff\xfe", "not UTF-8 (invalid start byte at byte 0)"),
        (b"{not json", "not JSON (Expecting property name enclosed in double quotes at char 1)"),
        (b"[" * 20_000 + b"]" * 20_000, "nests too deeply"),
        (b"[1, 2]", "must be a JSON object, got list"),
        (b'{"x": ' + b"9" * 5000 + b"}", "has a number that cannot be read (Exceeds the limit"),
        (b" " * (MAX_REQUEST_BYTES + 1), f"is {MAX_REQUEST_BYTES + 1} bytes; at most {MAX_REQUEST_BYTES}"),
    ],
)
def test_a_bad_payload_is_refused_with_what_was_wrong(payload: bytes, needle: str) -> None:
    with pytest.raises(RequestError) as caught:
        parse_request(payload, allow_empty=True)
    assert needle in str(caught.value)
    assert isinstance(caught.value, WireError) and isinstance(caught.value, ValueError)


def test_the_size_bound_is_inclusive() -> None:
    padded = b'{"a": 1}' + b" " * (MAX_REQUEST_BYTES - 8)
    assert len(padded) == MAX_REQUEST_BYTES
    assert parse_request(padded) == {"a": 1}
