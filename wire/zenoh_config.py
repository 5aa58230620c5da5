"""The one zenoh configuration every VSTB process uses: loopback TCP only, no scouting.

Topology (verified by tests/wire/test_zenoh_config.py): the gateway opens its session in `router`
mode listening on tcp/127.0.0.1:PORT; every other process (emulator, procedures, console, logs)
opens a `client` session connecting to that endpoint. The router forwards publications and
queries between its clients, so the emulator's `vstb/sim/truth` reaches a console and a procedure's
query reaches the emulator's queryable through the gateway. Multicast scouting and gossip are off,
a client listens on nothing, and shared memory is off, so the only sockets are TCP on 127.0.0.1.
"""

from __future__ import annotations

import json

import zenoh

from wire.errors import WireError

LOOPBACK = "127.0.0.1"
LISTEN_MODE = "router"
"""Mode of the session that listens (the gateway): it routes between the clients connected to it."""
CONNECT_MODE = "client"
"""Mode of every other session: one TCP link to the listener, no listening socket of its own."""


class ZenohConfigError(WireError, RuntimeError):
    """A session could not be configured or opened; the message says what to do."""


def _endpoint(port: int, role: str) -> str:
    if not isinstance(port, int) or isinstance(port, bool) or not 1 <= port <= 65535:
        raise ZenohConfigError(f"zenoh {role} port {port!r} is not a TCP port (1..65535)")
    return f"tcp/{LOOPBACK}:{port}"


def make_config(listen_port: int | None = None, connect_port: int | None = None) -> zenoh.Config:
    """Build the zenoh config: listen on tcp/127.0.0.1:listen_port (router) or connect to
    tcp/127.0.0.1:connect_port (client). Exactly one of the two must be given."""
    if (listen_port is None) == (connect_port is None):
        raise ZenohConfigError(
            "give exactly one of listen_port (the gateway) or connect_port (everyone else)"
        )
    if listen_port is not None:
        mode, listen, connect = LISTEN_MODE, [_endpoint(listen_port, "listen")], []
    else:
        mode, listen, connect = CONNECT_MODE, [], [_endpoint(connect_port, "connect")]  # type: ignore[arg-type]
    config = zenoh.Config()
    settings: dict[str, object] = {
        "mode": mode,
        "listen/endpoints": listen,
        "connect/endpoints": connect,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "transport/shared_memory/enabled": False,
        "adminspace/enabled": False,
    }
    for key, value in settings.items():
        config.insert_json5(key, json.dumps(value))
    return config


def open_session(listen_port: int | None = None, connect_port: int | None = None) -> zenoh.Session:
    """Open a zenoh session with `make_config`; ZenohConfigError says what failed and what to do."""
    config = make_config(listen_port=listen_port, connect_port=connect_port)
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        if listen_port is not None:
            hint = (
                f"is another gateway already listening on {LOOPBACK}:{listen_port}? "
                "choose another --zenoh port"
            )
        else:
            hint = f"is the gateway running with --zenoh {connect_port}? start it first"
        raise ZenohConfigError(f"cannot open zenoh session: {exc}; {hint}") from exc
