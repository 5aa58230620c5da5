"""Every zenoh key expression of the project, in one place (DESIGN.md "zenoh (ground side)").

Each key carries a rig segment, `vstb/<rig>/...` (default rig `vstb0`), so several testbeds can
share one zenoh router without seeing each other's traffic. Everyone (gateway, emulator,
procedures, console, benchmarks, tests) builds its keys from `RigKeys`, never from a literal.

Requests that act on the testbed (cmd, authority, reset, advance, sim/control) are sent to
`<key>/<client>`: the last chunk names the requester. The gateway takes the requester from that
chunk, never from the payload; with `--auth` the router's access control lets an authenticated
user query only the keys ending in its own user name (wire.zenoh_auth), so the chunk *is* the
authenticated session. Panic and status take no client chunk: anyone may ask.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from firmware_model.errors import quote
from wire.errors import WireError

ROOT = "vstb"
DEFAULT_RIG = "vstb0"

NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
"""A rig name or a client id: one plain key chunk (no '/', '*', '$', '@', '#', '?'), at most 64 chars."""


class KeyNameError(WireError, ValueError):
    """A rig name or client id that cannot be one chunk of a zenoh key expression."""


def check_name(name: object, what: str) -> str:
    """`name` if it is a usable key chunk (NAME_PATTERN); KeyNameError naming `what` otherwise."""
    if not isinstance(name, str) or NAME_PATTERN.fullmatch(name) is None:
        raise KeyNameError(
            f"{what} {quote(name)} must be 1-64 letters, digits, '_', '.' or '-', starting with a "
            "letter or digit (it is one chunk of a zenoh key)"
        )
    return name


@dataclass(frozen=True)
class RigKeys:
    """The key expressions of one rig: `RigKeys("vstb0").cmd == "vstb/vstb0/cmd"`."""

    rig: str = DEFAULT_RIG

    def __post_init__(self) -> None:
        check_name(self.rig, "rig name")

    def _key(self, *chunks: str) -> str:
        return "/".join((ROOT, self.rig, *chunks))

    @property
    def prefix(self) -> str:
        """Every key of this rig: `vstb/<rig>/**`."""
        return self._key("**")

    # queries answered by the gateway; the first five take a `/<client>` chunk (`for_client`)
    @property
    def cmd(self) -> str:
        return self._key("cmd")

    @property
    def authority(self) -> str:
        return self._key("authority")

    @property
    def reset(self) -> str:
        return self._key("reset")

    @property
    def advance(self) -> str:
        return self._key("advance")

    @property
    def sim_control(self) -> str:
        """Answered by the emulator (it checks the requester holds authority)."""
        return self._key("sim", "control")

    @property
    def panic(self) -> str:
        return self._key("panic")

    @property
    def status(self) -> str:
        return self._key("status")

    # publications
    @property
    def events(self) -> str:
        return self._key("events")

    @property
    def telemetry(self) -> str:
        return self._key("telemetry")

    @property
    def truth(self) -> str:
        """Published by the emulator."""
        return self._key("sim", "truth")

    @property
    def verdict(self) -> str:
        """Published by procedures, logged by the gateway."""
        return self._key("verdict")

    @property
    def holder(self) -> str:
        """Published by the gateway whenever it answers an authority request: who holds authority.
        (Not under `authority/`: that is where clients query, `authority/<client>`.)"""
        return self._key("holder")

    @property
    def client_keys(self) -> tuple[str, ...]:
        """The request keys that name their requester in a last `/<client>` chunk."""
        return (self.cmd, self.authority, self.reset, self.advance, self.sim_control)

    def for_client(self, key: str, client: str) -> str:
        """`<key>/<client>`: where `client` sends a request on one of `client_keys`."""
        if key not in self.client_keys:
            raise KeyNameError(f"{key} takes no client chunk; only {', '.join(self.client_keys)} do")
        return f"{key}/{check_name(client, 'client id')}"

    def any_client(self, key: str) -> str:
        """`<key>/*`: what the answering side declares its queryable on."""
        if key not in self.client_keys:
            raise KeyNameError(f"{key} takes no client chunk; only {', '.join(self.client_keys)} do")
        return f"{key}/*"

    def client_of(self, key_expr: object) -> str:
        """The requester named by the last chunk of a query's key expression (`<key>/<client>`)."""
        text = str(key_expr)
        for key in self.client_keys:
            if text.startswith(key + "/"):
                return check_name(text[len(key) + 1:], "client id")
        raise KeyNameError(f"{quote(text)} is not a request key of rig {self.rig}")


DEFAULT_KEYS = RigKeys()
