"""The emulator's zenoh side: `vstb/sim/truth` publication and the `vstb/sim/control` queryable.

The session comes from wire.zenoh_config (loopback only, no scouting, no gossip) and connects to
the gateway's port. Requests are parsed by wire.request; replies are UTF-8 JSON. A request that is
not a JSON object is rejected with the reason, never raised into zenoh's thread.
"""

from __future__ import annotations

import contextlib
import json
from typing import Any

from vstb_sim.emulator import Emulator
from wire.request import parse_request
from wire.zenoh_config import open_session

KEY_TRUTH = "vstb/sim/truth"
KEY_CONTROL = "vstb/sim/control"


class SimZenoh:
    """Publishes truth and serves control for one Emulator; `close()` undeclares and closes."""

    def __init__(self, emulator: Emulator, connect_port: int) -> None:
        self.emulator = emulator
        self.session = open_session(connect_port=connect_port)
        self.publish_errors = 0
        self._truth = self.session.declare_publisher(KEY_TRUTH)
        self._control = self.session.declare_queryable(KEY_CONTROL, self._on_query)
        emulator.truth_sink = self.publish_truth

    def publish_truth(self, truth: dict) -> None:
        try:
            self._truth.put(json.dumps(truth))
        except Exception:  # zenoh.ZError while closing: count it, never stop the tick loop
            self.publish_errors += 1

    def _on_query(self, query: Any) -> None:
        try:
            reply = self.emulator.control(parse_request(query.payload))
        except Exception as exc:  # whatever the request was, it gets an answer naming the problem
            self.emulator.stats.control_requests += 1
            self.emulator.stats.control_rejected += 1
            reply = {"status": "rejected", "reason": str(exc) or type(exc).__name__}
        with contextlib.suppress(Exception):  # the querier may be gone
            query.reply(KEY_CONTROL, json.dumps(reply, default=str))

    def close(self) -> None:
        self.emulator.truth_sink = None
        for entity in (self._control, self._truth):
            with contextlib.suppress(Exception):  # already gone with the session
                entity.undeclare()
        self.session.close()
