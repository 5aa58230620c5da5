"""A thin zenoh client of the gateway's ground interface (DESIGN.md, "zenoh (ground side)").

`GroundClient` is what a test conductor, a test buddy or the console holds: it sends the
queries (`vstb/cmd`, `vstb/authority`, `vstb/panic`, `vstb/reset`, `vstb/status`,
`vstb/sim/control`), subscribes to the publications (`vstb/telemetry`, `vstb/events`,
`vstb/sim/truth`) and publishes verdicts (`vstb/verdict`). It holds no test logic; the
procedure API (`procedures.api`) builds on it.

The session comes from `wire.zenoh_config.open_session`, so it is loopback only with
scouting and gossip off (or the `--zenoh-config` file, when one is given). Keys come from
`wire.keys` for the client's rig; cmd, authority, reset, advance and sim/control go to
`<key>/<client_id>`, which is how the gateway knows who asks. With a `credential` (`--auth`) the
client signs in as that user, and its client id is the user name: the router admits it only on its
own keys. A query the router does not admit gets no reply at all, so a query that gets none says
"not permitted (or no gateway)".
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import orjson
import zenoh

from procedures.errors import ProcedureError
from wire.keys import DEFAULT_RIG, RigKeys
from wire.zenoh_auth import Credential
from wire.zenoh_config import open_session

log = logging.getLogger(__name__)

JSON = zenoh.Encoding.APPLICATION_JSON
NOT_PERMITTED = "not permitted (or no gateway)"
"""What a query with no reply at all means: the router refused it, or nobody serves the key."""

DEFAULT_QUERY_TIMEOUT_S = 5.0
"""Wall-clock bound on one query: a query is answered at once, so this only catches a dead peer."""

DEFAULT_KEEPALIVE_S = 0.5
"""Wall-clock interval of authority keepalives while authority is held."""

FALLBACK_AUTHORITY_TIMEOUT_S = 5.0
"""The gateway's authority timeout when its grant does not say (a grant carries `timeout_s`): after
this much wall time without an answered keepalive, the client counts authority as lost."""


CLOSE_RELEASE_TIMEOUT_S = 1.0
"""Wall bound on giving authority back on close (s): a gateway that answers at all answers within
milliseconds, and one that is gone (its stack stopping under us, a Ctrl-C to the whole process group)
must not hold the close for the query timeout; the gateway's authority timeout frees it anyway."""


def _loads(payload: bytes) -> Any:
    """A publication's JSON: orjson (~5 us for a tick's telemetry where the json module took ~33), or the
    json module for what orjson refuses and it reads (NaN, from a publisher using the json module)."""
    try:
        return orjson.loads(payload)
    except orjson.JSONDecodeError:
        return json.loads(payload)


class GroundClientError(ProcedureError, RuntimeError):
    """A query got no usable answer: the message names the key, the request and what came back."""


class AuthorityLostError(GroundClientError):
    """Command authority was lost while held: keepalives went unanswered for the authority timeout,
    or the gateway refused one (expired, taken over). The message says which."""


AuthorityLostCallback = Callable[[str], None]


@dataclass(frozen=True)
class CommandReply:
    """The gateway's immediate answer to a command: accepted with an id, or rejected with a reason."""

    status: str
    command_id: int | None
    reason: str

    @property
    def accepted(self) -> bool:
        return self.status == "accepted"


@dataclass(frozen=True)
class AuthorityReply:
    """The gateway's answer to take/release/keepalive: granted, released, refused or ok."""

    status: str
    holder: str | None
    reason: str

    @property
    def held(self) -> bool:
        return self.status in ("granted", "ok")


JsonCallback = Callable[[dict[str, Any]], None]


class GroundClient:
    """One ground-side participant on the gateway's zenoh interface.

    Connects to the gateway listening on `tcp/127.0.0.1:zenoh_port` (or as `zenoh_config` says).
    `client_id` names this participant in every request key (command authority is held per
    client id); with a `credential` it must be the credential's user. Callbacks run on zenoh's
    threads: keep them short and thread-safe.

    While authority is held a keepalive thread refreshes it. When the gateway stops answering it
    warns once; once no keepalive was answered for the authority timeout (the grant's `timeout_s`,
    else FALLBACK_AUTHORITY_TIMEOUT_S), or the gateway refuses one, authority is lost:
    `authority_lost` holds the reason, `check_authority()` raises AuthorityLostError, and every
    `on_authority_lost` callback (also the constructor's) is called once with the reason.
    """

    def __init__(
        self,
        zenoh_port: int,
        client_id: str,
        query_timeout_s: float = DEFAULT_QUERY_TIMEOUT_S,
        keepalive_s: float = DEFAULT_KEEPALIVE_S,
        on_authority_lost: AuthorityLostCallback | None = None,
        *,
        rig: str = DEFAULT_RIG,
        credential: Credential | None = None,
        zenoh_config: str | None = None,
    ) -> None:
        if credential is not None and client_id != credential.user:
            raise GroundClientError(
                f"client id {client_id!r} must be the signed-in user {credential.user!r} "
                "(the router admits a user only on its own keys)")
        self.zenoh_port = zenoh_port
        self.client_id = client_id
        self.keys = RigKeys(rig)
        self._own = {key: self.keys.for_client(key, client_id) for key in self.keys.client_keys}
        self.query_timeout_s = query_timeout_s
        self.keepalive_s = keepalive_s
        self.authority_timeout_s = FALLBACK_AUTHORITY_TIMEOUT_S
        self.authority_lost: str | None = None
        """Why authority held by this client was lost (None while held, or never taken)."""
        self._lost_callbacks: list[AuthorityLostCallback] = [on_authority_lost] if on_authority_lost else []
        self._session = open_session(connect_port=None if zenoh_config else zenoh_port, keys=self.keys,
                                     credential=credential, config_file=zenoh_config)
        self._subscribers: list[Any] = []
        self._keepalive_stop = threading.Event()
        self._keepalive_thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._closed = False

    # ---- queries -------------------------------------------------------------------

    def _query(self, key: str, request: dict[str, Any], timeout_s: float | None = None) -> dict[str, Any]:
        """Send one JSON query and return the first JSON reply; raise if none or an error came back.

        A key that names its requester goes to `<key>/<client_id>`."""
        timeout = self.query_timeout_s if timeout_s is None else timeout_s
        payload = json.dumps(request)
        key = self._own.get(key, key)
        replies = self._session.get(key, payload=payload, encoding=JSON, timeout=timeout)
        errors: list[str] = []
        for reply in replies:
            if reply.ok is not None:
                text = reply.ok.payload.to_string()
                try:
                    answer = json.loads(text)
                except json.JSONDecodeError as exc:
                    raise GroundClientError(
                        f"{key}: reply to {payload} is not JSON ({exc}): {text[:200]!r}"
                    ) from exc
                if not isinstance(answer, dict):
                    raise GroundClientError(f"{key}: reply to {payload} is not a JSON object: {text[:200]!r}")
                return answer
            errors.append(reply.err.payload.to_string() if reply.err is not None else "empty reply")
        seen = (f"error replies {errors}" if errors
                else f"no reply within {timeout:.1f} s (wall): {NOT_PERMITTED}")
        raise GroundClientError(
            f"{key}: expected a reply to {payload} from the peer on "
            f"tcp/127.0.0.1:{self.zenoh_port}; seen {seen}"
        )

    def command(self, name: str, args: dict[str, Any] | None = None) -> CommandReply:
        """Send one mobility command; the gateway answers at once with accepted or rejected."""
        answer = self._query(self.keys.cmd,
                             {"client": self.client_id, "command": name, "args": dict(args or {})})
        command_id = answer.get("command_id")
        return CommandReply(
            status=str(answer.get("status", "")),
            command_id=int(command_id) if command_id is not None else None,
            reason=str(answer.get("reason") or ""),
        )

    def _authority(self, action: str, pace: bool | None = None,
                   timeout_s: float | None = None) -> AuthorityReply:
        request: dict[str, Any] = {"client": self.client_id, "action": action}
        if pace is not None:
            request["pace"] = pace
        answer = self._query(self.keys.authority, request, timeout_s)
        timeout_s = answer.get("timeout_s")
        number = isinstance(timeout_s, int | float) and not isinstance(timeout_s, bool)
        if number and math.isfinite(timeout_s) and timeout_s > 0:
            self.authority_timeout_s = float(timeout_s)
        holder = answer.get("holder")
        return AuthorityReply(
            status=str(answer.get("status", "")),
            holder=str(holder) if holder is not None else None,
            reason=str(answer.get("reason") or ""),
        )

    def take_authority(self, pace: bool = False) -> AuthorityReply:
        """Ask for command authority; while granted, a thread sends keepalives so it does not expire.

        `pace=True` asks for paced lockstep: while the rover is idle the testbed clock waits for this
        client's requests (`advance`), and an accepted command is answered one tick later."""
        reply = self._authority("take", pace)
        if reply.status == "granted":
            self.authority_lost = None
            self._start_keepalive()
        return reply

    def set_pace(self, pace: bool, hold_busy: bool = False) -> dict[str, Any]:
        """As the authority holder, turn pace on or off; `hold_busy` holds the clock while a command runs
        too (the holder then advances it), so a step mid-command lands on a repeatable tick."""
        request = {"client": self.client_id, "action": "pace", "pace": bool(pace),
                   "hold_busy": bool(hold_busy)}
        return self._query(self.keys.authority, request)

    def release_authority(self) -> AuthorityReply:
        """Stop the keepalives and give command authority back."""
        self._stop_keepalive()
        return self._authority("release")

    def _start_keepalive(self) -> None:
        with self._lock:
            if self._keepalive_thread is not None and self._keepalive_thread.is_alive():
                return
            self._keepalive_stop.clear()
            self._keepalive_thread = threading.Thread(
                target=self._keepalive_loop, name=f"authority-keepalive-{self.client_id}", daemon=True
            )
            self._keepalive_thread.start()

    def _stop_keepalive(self, join_s: float | None = None) -> None:
        with self._lock:
            thread = self._keepalive_thread
            self._keepalive_thread = None
        self._keepalive_stop.set()
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=self.query_timeout_s + 1.0 if join_s is None else join_s)

    def on_authority_lost(self, callback: AuthorityLostCallback) -> None:
        """Call `callback(reason)` once when authority held by this client is lost (keepalive thread)."""
        self._lost_callbacks.append(callback)

    def check_authority(self) -> None:
        """Raise AuthorityLostError if authority this client held was lost."""
        if self.authority_lost is not None:
            raise AuthorityLostError(f"{self.client_id}: command authority lost: {self.authority_lost}")

    def revoke_authority(self, reason: str) -> None:
        """Declare the authority this client holds lost, as a refused keepalive would (once): every
        Conductor wait on this client raises AuthorityLostError at once. For a supervisor ending the
        procedure that commands through it (the console quitting while a procedure runs)."""
        if self.authority_lost is None:
            self._lose_authority(reason)

    def _lose_authority(self, reason: str) -> None:
        self.authority_lost = reason
        log.warning("authority for %s lost: %s", self.client_id, reason)
        for callback in list(self._lost_callbacks):
            try:
                callback(reason)
            except Exception:  # a bad callback must not hide the loss from the others
                log.exception("authority_lost callback raised")

    def _keepalive_loop(self) -> None:
        """Refresh authority every keepalive_s; on a dead gateway warn once, and after the authority
        timeout without an answer declare authority lost (as on a refused keepalive) and stop."""
        last_answer = time.monotonic()
        warned = False
        while not self._keepalive_stop.wait(self.keepalive_s):
            try:
                reply = self._authority("keepalive")
            except GroundClientError as exc:
                silent_s = time.monotonic() - last_answer
                if silent_s >= self.authority_timeout_s:
                    self._lose_authority(
                        f"no keepalive answered for {silent_s:.1f} s (the authority timeout is "
                        f"{self.authority_timeout_s:g} s): the gateway is gone or unreachable; last: {exc}"
                    )
                    return
                if not warned:  # once: a dead gateway must not flood the log every keepalive_s
                    log.warning("authority keepalive for %s got no answer (authority is lost after %g s "
                                "without one): %s", self.client_id, self.authority_timeout_s, exc)
                    warned = True
                continue
            if not reply.held:
                self._lose_authority(f"keepalive {reply.status} (holder {reply.holder}): {reply.reason}")
                return
            if warned:
                log.info("authority keepalive for %s answered again", self.client_id)
                warned = False
            last_answer = time.monotonic()

    def panic(self, source: str = "") -> dict[str, Any]:
        """Latch the panic stop (anyone may); returns {"status": "latched", "time_s"}."""
        return self._query(self.keys.panic, {"client": self.client_id, "source": source or self.client_id})

    def reset(self) -> dict[str, Any]:
        """Clear the panic latch and faults (needs authority); returns {"status": "reset"} or a rejection."""
        return self._query(self.keys.reset, {"client": self.client_id})

    def status(self) -> dict[str, Any]:
        """The gateway's latest telemetry object."""
        return self._query(self.keys.status, {})

    def advance(self, ticks: int) -> dict[str, Any]:
        """Under pace, run `ticks` held testbed ticks; the answer, after they ran, is
        {"status": "ok", "tick", "time_s"} (the query timeout grows with the ticks asked for)."""
        return self._query(self.keys.advance, {"client": self.client_id, "ticks": int(ticks)},
                           timeout_s=self.query_timeout_s + 0.5 * int(ticks))

    def sim_control(self, action: str, **kwargs: Any) -> dict[str, Any]:
        """Ask the emulator (not the rover): move_anchor, inject_fault, add_obstacle or state."""
        return self._query(self.keys.sim_control, {"action": action, **kwargs})

    # ---- publications --------------------------------------------------------------

    def _subscribe(self, key: str, callback: JsonCallback) -> None:
        def on_sample(sample: Any) -> None:
            try:
                message = _loads(sample.payload.to_bytes())
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                log.warning("%s: dropped a sample that is not JSON: %s", key, exc)
                return
            try:
                callback(message)
            except Exception:  # a bad callback must not kill zenoh's delivery thread
                log.exception("%s: subscriber callback raised", key)

        self._subscribers.append(self._session.declare_subscriber(key, on_sample))

    def on_telemetry(self, callback: JsonCallback) -> None:
        """Call `callback(telemetry)` for every tick's telemetry from the gateway."""
        self._subscribe(self.keys.telemetry, callback)

    def on_event(self, callback: JsonCallback) -> None:
        """Call `callback(event)` for every event (accepted, started, completed, faulted, panic, ...)."""
        self._subscribe(self.keys.events, callback)

    def on_truth(self, callback: JsonCallback) -> None:
        """Call `callback(truth)` for every tick's ground truth from the emulator."""
        self._subscribe(self.keys.truth, callback)

    def publish_verdict(self, verdict: dict[str, Any]) -> None:
        """Publish one procedure verdict on vstb/verdict so the gateway records it into the MCAP."""
        self._session.put(self.keys.verdict, json.dumps(verdict), encoding=JSON)

    # ---- lifecycle -----------------------------------------------------------------

    def close(self) -> None:
        """Give back authority if held, undeclare subscribers, close the session. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self._keepalive_thread is not None:
            self._stop_keepalive(join_s=CLOSE_RELEASE_TIMEOUT_S)  # a daemon thread: one stuck in a query ends
            try:
                self._authority("release", timeout_s=CLOSE_RELEASE_TIMEOUT_S)
            except GroundClientError as exc:
                log.warning("could not release authority on close: %s", exc)
        self._stop_keepalive()
        for subscriber in self._subscribers:
            try:
                subscriber.undeclare()
            except Exception:  # the session may already be going away
                log.debug("undeclare failed", exc_info=True)
        self._subscribers.clear()
        self._session.close()

    def __enter__(self) -> GroundClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
