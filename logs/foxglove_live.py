"""`vstb foxglove`: watch a run live in Foxglove. A relay from the ground's zenoh to the Foxglove WebSocket
protocol (foxglove-sdk's server, 127.0.0.1 only).

It connects to the gateway's zenoh like any ground client (a `client` session, no listening socket of its
own; it sends nothing to the gateway) and subscribes to `vstb/telemetry`, `vstb/events` and
`vstb/sim/truth`. Each payload becomes SDK-typed messages (logs/foxglove_scene.py) on these channels:

| topic | type | from |
|---|---|---|
| `/pose/estimate`, `/pose/truth` | foxglove.PoseInFrame (frame `site`) | telemetry `pose`; truth |
| `/tf` | foxglove.FrameTransforms (world -> site -> rover_estimate / rover_truth) | the same |
| `/scene` | foxglove.SceneUpdate (rover model, goal, waydisc, goal line, umbilical) | telemetry + truth |
| `/rover/drive`, `/rover/steer` | JSON (schema from geometry's wheel names), for the Plot panel | telemetry |
| `/events` | foxglove.Log | events |
| `/telemetry` | JSON (vstb.Telemetry), as published, for Raw Messages | telemetry |

Log times are testbed time (ns from the testbed's time 0), so Foxglove's timeline is testbed time here as
in the MCAP. A payload that is not a JSON object, or has no usable pose, is counted in `stats` and dropped;
the relay keeps running. The server binds 127.0.0.1 only: there is no option for another address.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import foxglove
from foxglove.channels import FrameTransformsChannel, LogChannel, PoseInFrameChannel, SceneUpdateChannel

from logs import foxglove_scene as scene
from logs import schemas
from logs.errors import LogError, LogInputError
from wire.keys import DEFAULT_KEYS, KeyNameError, RigKeys
from wire.request import RequestError, parse_request
from wire.zenoh_auth import AuthFile, AuthFileError, Credential
from wire.zenoh_config import LOOPBACK, ZenohConfigError, open_session

DEFAULT_PORT = 8765
"""Foxglove's default WebSocket port (its "Open connection" dialog offers ws://localhost:8765)."""
READY_PREFIX = "vstb foxglove ready"
SERVER_NAME = "vstb"


class FoxgloveRelayError(LogError, RuntimeError):
    """The relay cannot start (the port in use, zenoh not reachable); the message says what to do."""


@dataclass
class RelayStats:
    """What the relay did; `dropped` counts payloads that were not usable (each kind by key)."""

    telemetry: int = 0
    truth: int = 0
    events: int = 0
    dropped: int = 0
    last_drop_reason: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class FoxgloveRelay:
    """The Foxglove WebSocket server on 127.0.0.1:`port` (0: any free port, see `.port`), fed from
    zenoh on 127.0.0.1:`zenoh_port` (the gateway's --zenoh). `close()` stops both."""

    def __init__(self, zenoh_port: int | None, port: int = DEFAULT_PORT, *, keys: RigKeys = DEFAULT_KEYS,
                 zenoh_config: str | None = None, credential: Credential | None = None) -> None:
        """Relay rig `keys.rig`, reached on tcp/127.0.0.1:`zenoh_port`, or as `zenoh_config` (a zenoh JSON5
        file, e.g. a shared zenohd) says; `credential` signs in to a gateway started with --auth (an
        observer is enough: the relay only listens)."""
        if not isinstance(port, int) or isinstance(port, bool) or not 0 <= port <= 65535:
            raise LogInputError(f"Foxglove port {port!r} is not a port number (0..65535)")
        self.stats = RelayStats()
        self._lock = threading.Lock()
        self._scene = scene.SceneState()
        self._context = foxglove.Context()
        ctx = self._context
        self._estimate = PoseInFrameChannel("/pose/estimate", context=ctx)
        self._truth = PoseInFrameChannel("/pose/truth", context=ctx)
        self._tf = FrameTransformsChannel("/tf", context=ctx)
        self._scene_channel = SceneUpdateChannel("/scene", context=ctx)
        self._log = LogChannel("/events", context=ctx)
        self._telemetry = foxglove.Channel("/telemetry", schema=schemas.VSTB_TELEMETRY, context=ctx)
        self._plots = {kind: foxglove.Channel(f"/rover/{kind}", schema=scene.actuator_schema(kind),
                                              context=ctx)
                       for kind in scene.ACTUATOR_FIELDS}
        try:
            self._server = foxglove.start_server(name=SERVER_NAME, host=LOOPBACK, port=port, context=ctx)
        except Exception as exc:  # the SDK raises its own error for a port in use
            raise FoxgloveRelayError(f"cannot serve Foxglove on {LOOPBACK}:{port}: {exc}; "
                                     "is another relay running? choose another --port") from exc
        try:
            self._session = open_session(connect_port=zenoh_port, keys=keys, config_file=zenoh_config,
                                         credential=credential)
        except Exception:
            self._server.stop()
            raise
        self._subscribers = [
            self._session.declare_subscriber(key, self._handler(key, on_payload))
            for key, on_payload in ((keys.telemetry, self.on_telemetry), (keys.truth, self.on_truth),
                                    (keys.events, self.on_event))
        ]
        self._closed = False

    @property
    def port(self) -> int:
        """The port the WebSocket server listens on (127.0.0.1)."""
        return self._server.port

    def _handler(self, key: str, on_payload: Callable[[dict], None]) -> Callable[[Any], None]:
        def on_sample(sample: Any) -> None:
            try:
                payload = parse_request(sample.payload)
                with self._lock:
                    on_payload(payload)
            except (RequestError, LogInputError) as exc:
                self._drop(f"{key}: {exc}")
            except Exception as exc:  # a payload nobody foresaw: count it, keep relaying
                self._drop(f"{key}: {type(exc).__name__}: {exc}")
        return on_sample

    def _drop(self, reason: str) -> None:
        self.stats.dropped += 1
        self.stats.last_drop_reason = reason

    # ---- payload -> channels (also called directly by tests; the caller holds no lock) ----------------

    def on_telemetry(self, telemetry: dict) -> None:
        """One `vstb/telemetry` payload: estimate pose, /tf, the scene, the wheel and steer plots."""
        pose = scene.estimate_pose(telemetry)
        if pose is None:
            raise LogInputError("telemetry without a numeric time_s and pose {x, y, heading}")
        t = scene.sim_ns(pose.time_s)
        self._estimate.log(scene.pose_in_frame(pose), log_time=t)
        self._tf.log(scene.transforms(pose, scene.ESTIMATE_FRAME), log_time=t)
        update = self._scene.update(telemetry)
        if update is not None:
            self._scene_channel.log(update, log_time=t)
        for kind, channel in self._plots.items():
            plot = scene.actuator_plot(kind, telemetry)
            if plot is not None:
                channel.log(plot, log_time=t)
        self._telemetry.log(telemetry, log_time=t)
        self.stats.telemetry += 1

    def on_truth(self, truth: dict) -> None:
        """One `vstb/sim/truth` payload: truth pose and /tf; the anchor for the umbilical."""
        pose = self._scene.on_truth(truth)
        if pose is None:
            raise LogInputError("truth without numeric time_s, x, y and heading")
        t = scene.sim_ns(pose.time_s)
        self._truth.log(scene.pose_in_frame(pose), log_time=t)
        self._tf.log(scene.transforms(pose, scene.TRUTH_FRAME), log_time=t)
        self.stats.truth += 1

    def on_event(self, event: dict) -> None:
        """One `vstb/events` payload as foxglove.Log."""
        log = scene.event_log(event)
        self._log.log(log, log_time=scene.sim_ns(_time_s(event)))
        self.stats.events += 1

    def close(self) -> None:
        """Undeclare the subscribers, close zenoh, stop the server. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        for subscriber in self._subscribers:
            with contextlib.suppress(Exception):  # the session may already be closing
                subscriber.undeclare()
        self._session.close()
        self._server.stop()

    def __enter__(self) -> FoxgloveRelay:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def _time_s(event: dict) -> float:
    try:
        return float(event.get("time_s") or 0.0)
    except (TypeError, ValueError):
        return 0.0


# ---- vstb foxglove ---------------------------------------------------------------------------------


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "foxglove",
        help="serve a running stack live to Foxglove (WebSocket on 127.0.0.1)",
        description="Relay the gateway's zenoh telemetry, truth and events to Foxglove's WebSocket protocol "
        "on 127.0.0.1: rover pose and TF, the scene (goal, waydisc, goal line, umbilical, rover model), "
        "wheel and steer plots, the event log. In Foxglove: Open connection > Foxglove WebSocket > "
        "ws://127.0.0.1:PORT, then import docs/foxglove-layout.json.",
    )
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--zenoh", type=int, metavar="PORT",
                       help="the gateway's zenoh port (tcp/127.0.0.1:PORT)")
    where.add_argument("--zenoh-config", metavar="FILE",
                       help="a zenoh JSON5 config to connect with instead (e.g. a shared zenohd router)")
    parser.add_argument("--rig", default=DEFAULT_KEYS.rig, metavar="NAME",
                        help=f"the rig to watch: keys vstb/NAME/... (default {DEFAULT_KEYS.rig})")
    parser.add_argument("--auth", default=None, metavar="FILE",
                        help="the gateway's --auth file: sign in as its first observer (or --user)")
    parser.add_argument("--user", default=None, metavar="NAME", help="with --auth: sign in as this user")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, metavar="PORT",
                        help=f"WebSocket port on 127.0.0.1 (default {DEFAULT_PORT}, Foxglove's default; "
                        "0 = any free port)")
    parser.set_defaults(func=run)


def _credential(args: argparse.Namespace) -> Credential | None:
    """Who the relay signs in as: --user, else the first observer of --auth; None without --auth."""
    if args.auth is None:
        if args.user is not None:
            raise LogInputError("--user needs --auth FILE (the users and passwords are in it)")
        return None
    users = AuthFile.load(args.auth)
    return users.user(args.user) if args.user is not None else users.first("observer")


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            relay = FoxgloveRelay(args.zenoh, args.port, keys=RigKeys(args.rig),
                                  zenoh_config=args.zenoh_config, credential=_credential(args))
        except (LogInputError, KeyNameError, ZenohConfigError, AuthFileError) as exc:  # a bad option: exit 2
            print(f"vstb foxglove: error: {exc}", file=sys.stderr, flush=True)
            return 2
        except Exception as exc:  # the port taken, zenoh unreachable: name it, exit 1
            print(f"vstb foxglove: error: {exc}", file=sys.stderr, flush=True)
            return 1
        with relay:
            print(f"{READY_PREFIX} ws=ws://{LOOPBACK}:{relay.port} zenoh={args.zenoh or args.zenoh_config} "
                  f"rig={args.rig} pid={os.getpid()}", flush=True)
            while not stop.wait(0.5):
                pass
            s = relay.stats
            print(f"vstb foxglove: relayed {s.telemetry} telemetry, {s.truth} truth, {s.events} events; "
                  f"{s.dropped} dropped", file=sys.stderr, flush=True)
        return 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
