"""The one zenoh configuration every VSTB process uses: loopback TCP only, no scouting.

Topology (verified by tests/wire/test_zenoh_config.py): the gateway opens its session in `router`
mode listening on tcp/127.0.0.1:PORT; every other process (emulator, procedures, console, logs)
opens a `client` session connecting to that endpoint. The router forwards publications and
queries between its clients, so the emulator's `vstb/sim/truth` reaches a console and a procedure's
query reaches the emulator's queryable through the gateway. Multicast scouting and gossip are off,
a client listens on nothing, and shared memory is off, so the only sockets are TCP on 127.0.0.1.

Two options change that default, and only when asked for:
- `auth` (router) / `credential` (client): `--auth FILE` (wire.zenoh_auth). The router requires
  usrpwd credentials and applies the access-control policy; a client signs in with its user.
- `config_file`: `--zenoh-config FILE`, a zenoh JSON5 config used as given (for instance a client
  of a shared `zenohd` on another host). It replaces the built config; the file owns its endpoints,
  scouting and security, so it cannot be combined with `auth`.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

import zenoh

from wire.errors import WireError
from wire.keys import DEFAULT_KEYS, RigKeys
from wire.zenoh_auth import AuthFile, Credential

LOOPBACK = "127.0.0.1"
LISTEN_MODE = "router"
"""Mode of the session that listens (the gateway): it routes between the clients connected to it."""
CONNECT_MODE = "client"
"""Mode of every other session: one TCP link to the listener, no listening socket of its own."""


SCOUTING_DELAY_MS = 0
"""How long `zenoh.open` waits for scouting to find peers (zenoh's default: 500 ms, which a router spends
idle in every open). With multicast scouting and gossip off there is nothing to find: every gateway
start, and so every stack start, waited half a second for nothing."""


ZENOH_RUNTIME = "(rx: (handover: app), acc: (handover: app))"
"""zenoh's runtime in every VSTB process, unless the environment sets ZENOH_RUNTIME already (zenoh reads
it when a process opens its first session): its receive and accept tasks run on the app runtime's
threads instead of threads of their own (6 zenoh threads a process instead of 9), so a sample changes
threads once fewer on its way to a callback. A Monte Carlo tick took 5.6 % less CPU and 3.9 % less wall
on average over 8 alternated pairs (less CPU in 7; docs/benchmarks.md, "Fourth round"). Callbacks still
run on threads of their own (zenoh-python's default), never on a runtime thread."""


class ZenohConfigError(WireError, RuntimeError):
    """A session could not be configured or opened; the message says what to do."""


def _endpoint(port: int, role: str) -> str:
    if not isinstance(port, int) or isinstance(port, bool) or not 1 <= port <= 65535:
        raise ZenohConfigError(f"zenoh {role} port {port!r} is not a TCP port (1..65535)")
    return f"tcp/{LOOPBACK}:{port}"


def make_config(listen_port: int | None = None, connect_port: int | None = None, *,
                auth: AuthFile | None = None, dictionary_file: str | None = None,
                keys: RigKeys = DEFAULT_KEYS, credential: Credential | None = None) -> zenoh.Config:
    """Build the zenoh config: listen on tcp/127.0.0.1:listen_port (router) or connect to
    tcp/127.0.0.1:connect_port (client). Exactly one of the two must be given.

    A router with `auth` requires usrpwd sign-in against `dictionary_file` (`auth`'s users, written
    by `open_session`) and applies `auth.access_control(keys)`; a client with `credential` signs in.
    """
    if (listen_port is None) == (connect_port is None):
        raise ZenohConfigError(
            "give exactly one of listen_port (the gateway) or connect_port (everyone else)"
        )
    if listen_port is not None:
        mode, listen, connect = LISTEN_MODE, [_endpoint(listen_port, "listen")], []
        if credential is not None:
            raise ZenohConfigError("the listening router takes `auth` (its users), not a credential")
    else:
        mode, listen, connect = CONNECT_MODE, [], [_endpoint(connect_port, "connect")]  # type: ignore[arg-type]
        if auth is not None:
            raise ZenohConfigError("a connecting client takes a `credential`, not the router's `auth`")
    if (auth is None) != (dictionary_file is None):
        raise ZenohConfigError("a router with auth needs its dictionary_file (open_session writes it)")
    config = zenoh.Config()
    settings: dict[str, object] = {
        "mode": mode,
        "listen/endpoints": listen,
        "connect/endpoints": connect,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "scouting/delay": SCOUTING_DELAY_MS,
        "transport/shared_memory/enabled": False,
        "adminspace/enabled": False,
    }
    if auth is not None:
        settings["transport/auth/usrpwd/dictionary_file"] = dictionary_file
        settings["access_control"] = auth.access_control(keys)
    if credential is not None:
        settings["transport/auth/usrpwd/user"] = credential.user
        settings["transport/auth/usrpwd/password"] = credential.password
    for key, value in settings.items():
        config.insert_json5(key, json.dumps(value))
    return config


def load_config_file(path: str | Path) -> zenoh.Config:
    """The zenoh JSON5 config in `path` (`--zenoh-config`); ZenohConfigError names the file."""
    if not Path(path).is_file():
        raise ZenohConfigError(f"--zenoh-config {path}: no such file")
    try:
        return zenoh.Config.from_file(str(path))
    except (zenoh.ZError, ValueError, OSError) as exc:
        raise ZenohConfigError(f"--zenoh-config {path}: not a usable zenoh config ({exc})") from None


def open_session(listen_port: int | None = None, connect_port: int | None = None, *,
                 auth: AuthFile | None = None, keys: RigKeys = DEFAULT_KEYS,
                 credential: Credential | None = None,
                 config_file: str | Path | None = None) -> zenoh.Session:
    """Open a zenoh session with `make_config` (or `config_file` as given), on ZENOH_RUNTIME's runtime;
    ZenohConfigError says what failed and what to do."""
    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)
    if config_file is not None:
        if auth is not None or credential is not None:
            raise ZenohConfigError(
                "--zenoh-config and --auth do not mix: put transport.auth in the zenoh config file")
        try:
            return zenoh.open(load_config_file(config_file))
        except zenoh.ZError as exc:
            raise ZenohConfigError(f"cannot open zenoh session with --zenoh-config {config_file}: "
                                   f"{exc}") from exc
    with contextlib.ExitStack() as cleanup:
        dictionary_file = None
        if auth is not None:
            # zenoh reads the dictionary when the session opens; it exists only for that moment
            handle, dictionary_file = tempfile.mkstemp(prefix="vstb-zenoh-users-")
            cleanup.callback(os.unlink, dictionary_file)
            with os.fdopen(handle, "w", encoding="utf-8") as out:
                out.write(auth.dictionary_text())
        config = make_config(listen_port=listen_port, connect_port=connect_port, auth=auth,
                             dictionary_file=dictionary_file, keys=keys, credential=credential)
        try:
            return zenoh.open(config)
        except zenoh.ZError as exc:
            if listen_port is not None:
                hint = (
                    f"is another gateway already listening on {LOOPBACK}:{listen_port}? "
                    "choose another --zenoh port"
                )
            elif credential is not None:
                hint = (f"is the gateway running with --zenoh {connect_port}, and do its --auth users "
                        f"include {credential.user} with this password?")
            else:
                hint = (f"is the gateway running with --zenoh {connect_port} (without --auth)? "
                        "start it first")
            raise ZenohConfigError(f"cannot open zenoh session: {exc}; {hint}") from exc
    raise AssertionError("unreachable")  # pragma: no cover - the with block returns or raises
