"""The gateway's zenoh interface (DESIGN.md "zenoh (ground side)") and command authority.

Queryables answer at once: validation is pure and never waits for a tick, except under pace
(paced lockstep, gateway.tick): there a request that releases a held tick (an accepted command,
a reset, a panic, `vstb/advance`) is answered after that tick ran. Handlers run on
zenoh's threads; everything they touch in the gateway is behind the gateway's model lock.
Every reply is a JSON object; a malformed request gets `{"status": "rejected", "reason"}` naming
what was wrong and is counted in `GroundStats.bad_requests`.

Keys come from wire.keys (`vstb/<rig>/...`). The requester of cmd, authority, reset and advance is
the last chunk of the query's key (`vstb/<rig>/cmd/<client>`), never the payload's "client": with
`--auth` the router's access control admits a user only on keys ending in its own name, so the
holder of authority is the authenticated session. Every answer to an authority request also
publishes the holder on `vstb/<rig>/holder`, so the emulator can let only the holder
change the testbed (vstb/<rig>/sim/control).
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import zenoh

from firmware_model.errors import QUOTE_MAX_CHARS, quote
from gateway.errors import GatewayError, GatewayInputError
from wire.keys import DEFAULT_KEYS, RigKeys
from wire.request import parse_request

JSON = zenoh.Encoding.APPLICATION_JSON
"""Every payload the gateway sends declares its encoding: UTF-8 JSON."""

NO_AUTHORITY = "no command authority"
DEFAULT_AUTHORITY_TIMEOUT_S = 5.0
"""Wall-clock silence after which the holder loses authority (clients keep alive every ~0.5 s)."""


class AuthorityError(GatewayError, ValueError):
    """A bad authority request (unknown action, missing client)."""


class Authority:
    """Command authority: one holder at a time, expiring after `timeout_s` of holder silence (wall).

    Any request from the holder (take, keepalive, a command, a reset) counts as a sign of life.
    Thread-safe; `clock` is injectable so tests step time instead of sleeping.
    """

    def __init__(self, timeout_s: float = DEFAULT_AUTHORITY_TIMEOUT_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if timeout_s <= 0:
            raise GatewayInputError(f"authority timeout must be > 0 s, got {timeout_s}")
        self.timeout_s = timeout_s
        self._clock = clock
        self._lock = threading.Lock()
        self._holder: str | None = None
        self._last_seen = 0.0
        self.expired_holders: list[str] = []
        """Holders that lost authority by silence, oldest first (for the log and tests)."""

    def _expire(self) -> None:
        if self._holder is not None and self._clock() - self._last_seen > self.timeout_s:
            self.expired_holders.append(self._holder)
            self._holder = None

    @property
    def holder(self) -> str | None:
        """The current holder, after expiry is applied."""
        with self._lock:
            self._expire()
            return self._holder

    def request(self, client: str, action: str) -> dict[str, Any]:
        """Handle take / release / keepalive; returns the reply object of DESIGN.md's table."""
        if not client:
            raise AuthorityError("missing 'client': every authority request names its client id")
        with self._lock:
            self._expire()
            holder = self._holder
            if action == "take":
                if holder is None or holder == client:
                    self._holder, self._last_seen = client, self._clock()
                    return {"status": "granted", "holder": client, "reason": "", "timeout_s": self.timeout_s}
                return {"status": "refused", "holder": holder, "reason": f"authority is held by {holder}"}
            if action == "release":
                if holder == client:
                    self._holder = None
                    return {"status": "released", "holder": None, "reason": ""}
                why = "nobody holds authority" if holder is None else f"authority is held by {holder}"
                return {"status": "refused", "holder": holder, "reason": why}
            if action == "keepalive":
                if holder == client:
                    self._last_seen = self._clock()
                    return {"status": "ok", "holder": client, "reason": ""}
                why = ("authority expired or was never taken" if holder is None
                       else f"authority is held by {holder}")
                return {"status": "refused", "holder": holder, "reason": why}
        raise AuthorityError(f"unknown authority action {quote(action)}; use take, release or keepalive")

    def check(self, client: str | None) -> str | None:
        """None if `client` holds authority (and refresh it), else the rejection reason."""
        with self._lock:
            self._expire()
            if client and client == self._holder:
                self._last_seen = self._clock()
                return None
            return NO_AUTHORITY


def _label(value: object, default: str) -> str:
    """A free-text name from a payload (panic's client and source), at most QUOTE_MAX_CHARS long."""
    return value[:QUOTE_MAX_CHARS] if isinstance(value, str) and value else default


class GatewayCore(Protocol):
    """What the ground interface needs from the gateway (gateway.tick.Gateway implements it)."""

    def submit(self, client: str, command: Any, args: Any) -> dict[str, Any]: ...
    def panic(self, client: str, source: str) -> dict[str, Any]: ...
    def reset(self, client: str) -> dict[str, Any]: ...
    def advance(self, ticks: int) -> dict[str, Any]: ...
    def set_pace(self, on: bool, still_valid: Callable[[], bool] | None = None,
                 hold_busy: bool = False) -> bool: ...
    @property
    def pace(self) -> bool: ...
    def status(self) -> dict[str, Any]: ...
    def record_command_request(self, client: str | None, command: Any, args: Any,
                               reply: dict[str, Any]) -> None: ...
    def record_external(self, topic: str, obj: dict[str, Any]) -> None: ...


@dataclass
class GroundStats:
    """Counters of the zenoh interface."""

    queries: int = 0
    bad_requests: int = 0
    published: int = 0
    publish_errors: int = 0
    bad_samples: int = 0
    """vstb/verdict or vstb/sim/truth samples that were not JSON objects: dropped."""


class GroundServer:
    """Declares the gateway's queryables, publishers and log-only subscribers on one session."""

    def __init__(self, session: Any, gateway: GatewayCore, authority: Authority,
                 keys: RigKeys = DEFAULT_KEYS) -> None:
        self.session = session
        self.gateway = gateway
        self.authority = authority
        self.keys = keys
        self.stats = GroundStats()
        # Events are few and procedures wait on them: block rather than drop under congestion.
        self._events_pub = session.declare_publisher(
            keys.events, encoding=JSON, congestion_control=zenoh.CongestionControl.BLOCK)
        # Telemetry in real time may be dropped under congestion: a slow ground client must never stall
        # the tick. Under pace the testbed waits for the ground anyway, and a conductor that lost a tick's
        # telemetry saw a different run (the soak found one waiting 20 s for a tick it never got).
        self._telemetry_pub = session.declare_publisher(keys.telemetry, encoding=JSON)
        self._telemetry_paced_pub = session.declare_publisher(
            keys.telemetry, encoding=JSON, congestion_control=zenoh.CongestionControl.BLOCK)
        self._holder_pub = session.declare_publisher(keys.holder, encoding=JSON)
        by_client: dict[str, Callable[[str, dict[str, Any]], dict[str, Any]]] = {
            keys.cmd: self._on_cmd,
            keys.authority: self._on_authority,
            keys.reset: self._on_reset,
            keys.advance: self._on_advance,
        }
        anyone: dict[str, Callable[[str | None, dict[str, Any]], dict[str, Any]]] = {
            keys.panic: self._on_panic,
            keys.status: self._on_status,
        }
        self._entities: list[Any] = []
        for key, handler in by_client.items():
            self._entities.append(session.declare_queryable(
                keys.any_client(key), self._query_handler(key, handler, by_key=True)))
        for key, handler in anyone.items():
            self._entities.append(session.declare_queryable(key, self._query_handler(key, handler)))
        self._entities.append(session.declare_subscriber(keys.verdict, self._sample_handler("/verdicts")))
        self._entities.append(session.declare_subscriber(keys.truth, self._sample_handler("truth")))

    # ---- publishing (called by the gateway's tick) ----------------------------------------------

    def publish_event(self, event: dict[str, Any]) -> None:
        self._publish(self._events_pub, event)

    def publish_telemetry(self, telemetry: dict[str, Any], payload: bytes | None = None) -> None:
        """Publish telemetry; `payload`, when given, is it already encoded (the tick encodes it once).
        Under pace (`telemetry["pace"]`) it is never dropped for congestion."""
        publisher = self._telemetry_paced_pub if telemetry.get("pace") else self._telemetry_pub
        self._publish(publisher, telemetry, payload)

    def _publish_holder(self) -> None:
        """Who holds authority, valid for the authority timeout (the holder's keepalives renew it)."""
        self._publish(self._holder_pub, {"holder": self.authority.holder,
                                         "valid_s": self.authority.timeout_s})

    def _check(self, client: str) -> str | None:
        """`Authority.check`, and a holder announcement when it passes: a holder that commands (or
        advances) keeps its authority fresh at the emulator too, as at the gateway."""
        reason = self.authority.check(client)
        if reason is None:
            self._publish_holder()
        return reason

    def _publish(self, publisher: Any, obj: dict[str, Any], payload: bytes | None = None) -> None:
        try:
            publisher.put(payload if payload is not None else json.dumps(obj, default=str))
            self.stats.published += 1
        except Exception:  # zenoh.ZError when the session is closing: count, never raise into the tick
            self.stats.publish_errors += 1

    # ---- queries --------------------------------------------------------------------------------

    def _query_handler(self, key: str, handler: Callable[[Any, dict[str, Any]], dict[str, Any]],
                       by_key: bool = False) -> Callable[[Any], None]:
        def on_query(query: Any) -> None:
            self.stats.queries += 1
            try:
                client = self.keys.client_of(query.key_expr) if by_key else None
                request = parse_request(query.payload, allow_empty=True)
                reply = handler(client, request)
            except (ValueError, AuthorityError) as exc:
                self.stats.bad_requests += 1
                reply = {"status": "rejected", "reason": f"{key}: {exc}"}
            except Exception as exc:  # a request nobody foresaw still gets an answer, and the gateway goes on
                self.stats.bad_requests += 1
                reply = {"status": "rejected", "reason": f"{key}: cannot handle this request "
                                                         f"({type(exc).__name__}: {quote(str(exc))})"}
            try:
                query.reply(query.key_expr, json.dumps(reply, default=str), encoding=JSON)
            except Exception:  # the querier went away: nothing to answer
                self.stats.publish_errors += 1
        return on_query

    def _on_cmd(self, client: str, request: dict[str, Any]) -> dict[str, Any]:
        command, args = request.get("command"), request.get("args", {})
        reason = self._check(client)
        if reason is not None:
            reply = {"status": "rejected", "reason": reason}
            self.gateway.record_command_request(client, command, args, reply)
            return reply
        return self.gateway.submit(client, command, args)

    def _on_authority(self, client: str, request: dict[str, Any]) -> dict[str, Any]:
        try:
            return self._authority_reply(client, request)
        finally:
            self._publish_holder()

    def _authority_reply(self, client: str, request: dict[str, Any]) -> dict[str, Any]:
        action = request.get("action")
        if not isinstance(action, str):
            raise GatewayInputError("missing 'action' (take, release, keepalive or pace)")
        pace = request.get("pace", False)
        if not isinstance(pace, bool):
            raise GatewayInputError(f"'pace' must be true or false, got {quote(pace)}")
        hold_busy = request.get("hold_busy", False)
        if not isinstance(hold_busy, bool):
            raise GatewayInputError(f"'hold_busy' must be true or false, got {quote(hold_busy)}")
        if action == "pace":
            reason = self._check(client)
            if reason is not None:
                return {"status": "refused", "holder": self.authority.holder, "reason": reason, "pace": False}
            return self._pace_reply({"status": "ok", "holder": client, "reason": ""}, client, pace, hold_busy)
        reply = self.authority.request(client, action)
        if action == "take" and reply["status"] == "granted":
            return self._pace_reply(reply, client, pace)
        if action == "release" and reply["status"] == "released":
            self.gateway.set_pace(False)
        reply["pace"] = self.gateway.pace if self.authority.holder == client else False
        return reply

    def _pace_reply(self, reply: dict[str, Any], client: str, pace: bool,
                    hold_busy: bool = False) -> dict[str, Any]:
        """Set pace for the holder `client` (it ends when `client` no longer holds authority)."""
        on = self.gateway.set_pace(pace, lambda: self.authority.holder == client, hold_busy)
        reply = {**reply, "pace": on}
        if pace and not on:
            reply["reason"] = "pace needs the lockstep clock"
        return reply

    def _on_panic(self, _client: None, request: dict[str, Any]) -> dict[str, Any]:
        # anyone may panic: the payload's names are only labels for the log, cut to a quote's length
        client = _label(request.get("client"), "anonymous")
        return self.gateway.panic(client, _label(request.get("source"), client))

    def _on_reset(self, client: str, _request: dict[str, Any]) -> dict[str, Any]:
        reason = self._check(client)
        if reason is not None:
            return {"status": "rejected", "reason": reason}
        return self.gateway.reset(client)

    def _on_advance(self, client: str, request: dict[str, Any]) -> dict[str, Any]:
        reason = self._check(client)
        if reason is not None:
            return {"status": "rejected", "reason": reason}
        return self.gateway.advance(request.get("ticks"))

    def _on_status(self, _client: None, _request: dict[str, Any]) -> dict[str, Any]:
        status = dict(self.gateway.status())
        status["authority"] = self.authority.holder
        status["rig"] = self.keys.rig
        return status

    # ---- log-only subscriptions -----------------------------------------------------------------

    def _sample_handler(self, topic: str) -> Callable[[Any], None]:
        def on_sample(sample: Any) -> None:
            try:
                obj = parse_request(sample.payload, allow_empty=True)
            except ValueError:
                self.stats.bad_samples += 1
                return
            self.gateway.record_external(topic, obj)
        return on_sample

    def close(self) -> None:
        """Undeclare everything (the session itself belongs to the caller)."""
        for entity in (*self._entities, self._events_pub, self._telemetry_pub, self._telemetry_paced_pub,
                       self._holder_pub):
            with contextlib.suppress(Exception):  # already closed with the session
                entity.undeclare()
        self._entities.clear()
