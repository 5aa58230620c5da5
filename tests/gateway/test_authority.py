"""Command authority: one holder, take/release/keepalive, expiry on silence (stepped clock, no sleeps)."""

from __future__ import annotations

import pytest

from gateway.ground import NO_AUTHORITY, Authority, AuthorityError


class SteppedClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_one_holder_at_a_time_and_release():
    auth = Authority(timeout_s=3.0, clock=SteppedClock())
    assert auth.request("tc", "take") == {"status": "granted", "holder": "tc", "reason": "",
                                          "timeout_s": auth.timeout_s}
    refused = auth.request("buddy", "take")
    assert refused["status"] == "refused" and refused["holder"] == "tc" and "held by tc" in refused["reason"]
    assert auth.check("buddy") == NO_AUTHORITY
    assert auth.check("tc") is None
    assert auth.request("buddy", "release")["status"] == "refused"
    assert auth.request("tc", "release")["status"] == "released"
    assert auth.holder is None
    assert auth.check("tc") == NO_AUTHORITY
    assert auth.request("buddy", "take")["status"] == "granted"


def test_expiry_when_the_holder_goes_silent_and_keepalive_prevents_it():
    clock = SteppedClock()
    auth = Authority(timeout_s=3.0, clock=clock)
    auth.request("tc", "take")
    for _ in range(10):  # 10 keepalives 2 s apart: 20 s held
        clock.now += 2.0
        assert auth.request("tc", "keepalive")["status"] == "ok"
    clock.now += 3.5
    assert auth.holder is None and auth.expired_holders == ["tc"]
    answer = auth.request("tc", "keepalive")
    assert answer["status"] == "refused" and "expired" in answer["reason"]
    assert auth.request("other", "take")["status"] == "granted"


def test_a_command_from_the_holder_counts_as_a_sign_of_life():
    clock = SteppedClock()
    auth = Authority(timeout_s=3.0, clock=clock)
    auth.request("tc", "take")
    clock.now += 2.5
    assert auth.check("tc") is None
    clock.now += 2.5
    assert auth.check("tc") is None  # 5 s after take, 2.5 s after the last command


def test_bad_requests_are_named():
    auth = Authority(timeout_s=1.0)
    with pytest.raises(AuthorityError, match="unknown authority action 'grab'"):
        auth.request("tc", "grab")
    with pytest.raises(AuthorityError, match="missing 'client'"):
        auth.request("", "take")
    with pytest.raises(ValueError, match="must be > 0 s"):
        Authority(timeout_s=0)
