"""`--auth FILE`: who may do what on a rig, enforced by zenoh's own authentication and access control.

The file holds one user a line, `USER:PASSWORD:ROLE` (`#` starts a comment). The gateway's router
turns on `transport.auth.usrpwd` with a dictionary of those users (a session with a wrong password
or no credentials is refused when it opens) and an `access_control` policy, default deny:

    conductor  queries cmd, authority, reset, advance and sim/control, each only on the key ending
               in its own user name (wire.keys: `<key>/<user>`), so the requester chunk the gateway
               and the emulator read *is* the authenticated session; also what an observer may do,
               and publishing verdicts
    observer   subscribes to telemetry, events, truth and the authority holder; queries status
               (hearing only: no one but the gateway and the emulator publishes on those keys)
    testbed    the emulator: serves sim/control, publishes truth, hears the authority holder
    guest      nothing but panic
    (everyone) panic

A query on a key its user may not use gets no reply at all (the router drops it), which the client
reports as "not permitted (or no gateway)". The gateway's own session lives in the router, so the
policy never applies to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_model.errors import quote
from wire.errors import WireError
from wire.keys import RigKeys, check_name

ROLES = ("conductor", "observer", "testbed", "guest")


class AuthFileError(WireError, ValueError):
    """An --auth file that cannot be used: the message names the file, the line and what is wrong."""


@dataclass(frozen=True)
class Credential:
    """One user of the rig: the zenoh usrpwd user and password, and its role (ROLES)."""

    user: str
    password: str
    role: str


@dataclass(frozen=True)
class AuthFile:
    """The users of one `--auth FILE`."""

    path: str
    credentials: tuple[Credential, ...]

    @classmethod
    def load(cls, path: str | Path) -> AuthFile:
        """Read and check `path`; AuthFileError names the line and what is wrong."""
        try:
            text = Path(path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise AuthFileError(f"--auth {path}: cannot read it ({exc})") from None
        credentials: list[Credential] = []
        for number, raw in enumerate(text.splitlines(), start=1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.split(":")
            if len(parts) != 3:
                raise AuthFileError(f"--auth {path} line {number}: expected USER:PASSWORD:ROLE")
            user, password, role = (p.strip() for p in parts)
            try:
                check_name(user, "user")
            except ValueError as exc:
                raise AuthFileError(f"--auth {path} line {number}: {exc}") from None
            if not password:
                raise AuthFileError(f"--auth {path} line {number}: user {user} has an empty password")
            if role not in ROLES:
                raise AuthFileError(
                    f"--auth {path} line {number}: role {quote(role)} is not one of {', '.join(ROLES)}")
            if any(c.user == user for c in credentials):
                raise AuthFileError(f"--auth {path} line {number}: user {user} is listed twice")
            credentials.append(Credential(user, password, role))
        if not credentials:
            raise AuthFileError(f"--auth {path}: no users (one USER:PASSWORD:ROLE a line)")
        return cls(str(path), tuple(credentials))

    def first(self, role: str) -> Credential:
        """The first user with `role` (the one a stack's emulator or conductor signs in as)."""
        for credential in self.credentials:
            if credential.role == role:
                return credential
        raise AuthFileError(f"--auth {self.path}: no user with role {role}")

    def user(self, name: str) -> Credential:
        """The credential of user `name`."""
        for credential in self.credentials:
            if credential.user == name:
                return credential
        raise AuthFileError(f"--auth {self.path}: no user {quote(name)}")

    def dictionary_text(self) -> str:
        """zenoh's usrpwd dictionary file: `user:password` a line."""
        return "".join(f"{c.user}:{c.password}\n" for c in self.credentials)

    def access_control(self, keys: RigKeys) -> dict[str, Any]:
        """The router's `access_control` section for rig `keys` (default deny; see the module doc)."""
        # flows are seen from the router: ingress = from the user, egress = to the user
        def allow(rule_id: str, key_exprs: list[str], ingress: list[str], egress: list[str]
                  ) -> list[dict[str, Any]]:
            return [{"id": f"{rule_id}{suffix}", "permission": "allow", "flows": [flow], "messages": messages,
                     "key_exprs": key_exprs}
                    for suffix, flow, messages in (("-in", "ingress", ingress), ("-out", "egress", egress))]

        asks = (["query"], ["reply"])  # a user asks and hears the answer
        # a publisher hears of subscribers by their declarations, or it sends nothing
        publishes = (["put"], ["declare_subscriber"])
        hears = (["declare_subscriber"], ["put"])
        rule_sets = {
            "panic": allow("panic", [keys.panic], *asks),
            "status": allow("status", [keys.status], *asks),
            "listen": allow("listen", [keys.telemetry, keys.events, keys.truth, keys.holder], *hears),
            "verdict": allow("verdict", [keys.verdict], *publishes),
            "testbed": allow("testbed", [keys.any_client(keys.sim_control)],
                             ["declare_queryable", "reply"], ["query"]),
            "truth": allow("truth", [keys.truth], *publishes),
            "holder": allow("holder", [keys.holder], *hears),
        }
        users = [c.user for c in self.credentials]
        subjects = [{"id": f"user-{user}", "usernames": [user]} for user in users]
        policies: list[dict[str, Any]] = []

        def grant(names: list[str], subject_ids: list[str]) -> None:
            policies.append({"rules": [r["id"] for name in names for r in rule_sets[name]],
                             "subjects": subject_ids})

        grant(["panic"], [f"user-{u}" for u in users])
        for c in self.credentials:
            subject = [f"user-{c.user}"]
            if c.role in ("conductor", "observer"):
                grant(["listen", "status"], subject)
            if c.role == "conductor":
                name = f"conduct-{c.user}"
                own_keys = [keys.for_client(key, c.user) for key in keys.client_keys]
                rule_sets[name] = allow(name, own_keys, *asks)
                grant([name, "verdict"], subject)
            if c.role == "testbed":
                grant(["testbed", "truth", "holder"], subject)
        rules = [rule for pair in rule_sets.values() for rule in pair]
        return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
                "policies": policies}
