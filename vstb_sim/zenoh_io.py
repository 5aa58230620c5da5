"""The emulator's zenoh side: `vstb/<rig>/sim/truth` publication and the `vstb/<rig>/sim/control`
queryable (keys from wire.keys).

The session comes from wire.zenoh_config (loopback only, no scouting, no gossip; `--auth` signs in
as the auth file's testbed user; `--zenoh-config` uses that file) and connects to the gateway's
port. Requests are parsed by wire.request; replies are UTF-8 JSON and say so (Encoding). A request
that is not a JSON object is rejected with the reason, never raised into zenoh's thread.

Only the holder of command authority may change the testbed (move the anchor, inject a fault, add
an obstacle); anyone who may query the key may read `state`. The requester is the last key chunk
(`vstb/<rig>/sim/control/<client>`; under `--auth` the router admits a user only on its own chunk),
and the holder is what the gateway last published on `vstb/<rig>/holder`, valid for the
`valid_s` it announced (the holder's keepalives renew it).
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from vstb_sim.emulator import Emulator
from vstb_sim.errors import SimInputError
from wire.keys import DEFAULT_KEYS, RigKeys
from wire.request import parse_request
from wire.zenoh_auth import Credential
from wire.zenoh_config import open_session

JSON = zenoh.Encoding.APPLICATION_JSON
READ_ONLY_ACTIONS = frozenset({"state"})
NOT_HOLDER = "no command authority: only the authority holder may change the testbed"


class HolderView:
    """The authority holder as the gateway last announced it, expiring after its `valid_s` (wall)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._holder: str | None = None
        self._until = 0.0

    def update(self, announcement: dict[str, Any]) -> None:
        holder, valid_s = announcement.get("holder"), announcement.get("valid_s")
        if not isinstance(valid_s, int | float) or isinstance(valid_s, bool) or not valid_s > 0:
            valid_s = 0.0
        with self._lock:
            self._holder = holder if isinstance(holder, str) else None
            self._until = self._clock() + float(valid_s)

    def holds(self, client: str) -> bool:
        with self._lock:
            return self._holder == client and self._clock() <= self._until


class SimZenoh:
    """Publishes truth and serves control for one Emulator; `close()` undeclares and closes."""

    def __init__(self, emulator: Emulator, connect_port: int | None, keys: RigKeys = DEFAULT_KEYS,
                 credential: Credential | None = None, config_file: str | None = None) -> None:
        self.emulator = emulator
        self.keys = keys
        self.session = open_session(connect_port=connect_port, keys=keys, credential=credential,
                                    config_file=config_file)
        self.publish_errors = 0
        self.holder = HolderView()
        # Every tick's truth, never dropped for congestion: the emulator is a simulation, so it may wait
        # for a slow subscriber, and a conductor that lost a tick's truth judged (or paced) another run.
        self._truth = self.session.declare_publisher(keys.truth, encoding=JSON,
                                                     congestion_control=zenoh.CongestionControl.BLOCK)
        self._holder_sub = self.session.declare_subscriber(keys.holder, self._on_holder)
        self._control = self.session.declare_queryable(keys.any_client(keys.sim_control), self._on_query)
        emulator.truth_sink = self.publish_truth

    def publish_truth(self, truth: dict) -> None:
        try:
            self._truth.put(json.dumps(truth))
        except Exception:  # zenoh.ZError while closing: count it, never stop the tick loop
            self.publish_errors += 1

    def _on_holder(self, sample: Any) -> None:
        with contextlib.suppress(ValueError):  # not an announcement: keep the last one
            self.holder.update(parse_request(sample.payload))

    def _on_query(self, query: Any) -> None:
        try:
            client = self.keys.client_of(query.key_expr)
            request = parse_request(query.payload)
            if request.get("action") not in READ_ONLY_ACTIONS and not self.holder.holds(client):
                raise SimInputError(NOT_HOLDER)
            reply = self.emulator.control(request)
        except Exception as exc:  # whatever the request was, it gets an answer naming the problem
            self.emulator.stats.control_requests += 1
            self.emulator.stats.control_rejected += 1
            reply = {"status": "rejected", "reason": str(exc) or type(exc).__name__}
        with contextlib.suppress(Exception):  # the querier may be gone
            query.reply(query.key_expr, json.dumps(reply, default=str), encoding=JSON)

    def close(self) -> None:
        self.emulator.truth_sink = None
        for entity in (self._control, self._holder_sub, self._truth):
            with contextlib.suppress(Exception):  # already gone with the session
                entity.undeclare()
        self.session.close()
