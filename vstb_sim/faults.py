"""Fault injection: what breaks, where, and when (sim time).

Spec syntax (CLI `--fault`, repeatable): `KIND[:NODE]@T_S[+DURATION_S]`, e.g. `drive_stall:LF@12`,
`can_silence:STEER_RR@5+3`, `imu_dropout@20`, `crash@30`. Without a duration a fault stays.

Kinds and what hardware would show:
- drive_stall:WHEEL  the wheel locks; its controller reports the FAULT stall bit and high current.
- steer_stall:CORNER the steer actuator locks at its angle; the FAULT stall bit on its status.
- imu_dropout        no IMU packets (SYNC's IMU_COUNT stops advancing).
- can_silence:NODE   the node sends nothing (status and heartbeat); it still hears commands.
- heartbeat_loss:NODE the node's heartbeat stops; its status frames continue.
- crash              the emulator process exits abruptly (os._exit), mid-run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_model import geometry
from firmware_model.errors import quote
from vstb_sim.errors import SimInputError

FAULT_KINDS: tuple[str, ...] = (
    "drive_stall",
    "steer_stall",
    "imu_dropout",
    "can_silence",
    "heartbeat_loss",
    "crash",
)
NODES: tuple[str, ...] = (
    *(f"DRIVE_{w}" for w in geometry.WHEELS),
    *(f"STEER_{c}" for c in geometry.STEERED),
    "UMBILICAL",
    "HAZCAM",
)
"""CAN controller nodes, as the DBC names them (BU_)."""


@dataclass(frozen=True)
class FaultSpec:
    """One injected fault. `node` is a DBC node name (DRIVE_LF, STEER_RR, UMBILICAL, HAZCAM) or None."""

    kind: str
    node: str | None
    at_s: float
    duration_s: float | None = None

    def active(self, time_s: float) -> bool:
        if time_s < self.at_s:
            return False
        return self.duration_s is None or time_s < self.at_s + self.duration_s

    def as_dict(self) -> dict:
        return {"kind": self.kind, "node": self.node, "at_s": self.at_s, "duration_s": self.duration_s}


def _node_for(kind: str, node: str | None) -> str | None:
    if kind in ("imu_dropout", "crash"):
        if node:
            raise SimInputError(f"fault {kind} takes no node, got {quote(node)}")
        return None
    if not node:
        example = "LF" if "stall" in kind else "DRIVE_LF"
        raise SimInputError(f"fault {kind} needs a node, e.g. {kind}:{example}")
    name = node.upper()
    if kind == "drive_stall":
        name = name.removeprefix("DRIVE_")
        if name not in geometry.WHEELS:
            raise SimInputError(
                f"drive_stall node {quote(node)} is not a wheel: {', '.join(geometry.WHEELS)}")
        return f"DRIVE_{name}"
    if kind == "steer_stall":
        name = name.removeprefix("STEER_")
        if name not in geometry.STEERED:
            raise SimInputError(
                f"steer_stall node {quote(node)} is not a steered corner: {', '.join(geometry.STEERED)}"
            )
        return f"STEER_{name}"
    if name not in NODES:
        raise SimInputError(f"{kind} node {quote(node)} is not a CAN node: {', '.join(NODES)}")
    return name


def make_fault(kind: str, node: str | None, at_s: float, duration_s: float | None = None) -> FaultSpec:
    """A validated FaultSpec; ValueError names what is wrong."""
    if kind not in FAULT_KINDS:
        raise SimInputError(f"unknown fault kind {quote(kind)}: choose one of {', '.join(FAULT_KINDS)}")
    if not (isinstance(at_s, int | float) and math.isfinite(at_s) and at_s >= 0.0):
        raise SimInputError(f"fault time must be a sim time >= 0 s, got {quote(at_s)}")
    if duration_s is not None and not (
        isinstance(duration_s, int | float) and math.isfinite(duration_s) and duration_s > 0.0
    ):
        raise SimInputError(f"fault duration must be > 0 s, got {quote(duration_s)}")
    return FaultSpec(
        kind, _node_for(kind, node), float(at_s), None if duration_s is None else float(duration_s)
    )


def parse_fault(text: str) -> FaultSpec:
    """Parse `KIND[:NODE]@T_S[+DURATION_S]`; ValueError names what is wrong."""
    head, sep, when = text.strip().partition("@")
    if not sep or not when:
        raise SimInputError(
            f"fault {quote(text)} needs a sim time: KIND[:NODE]@T_S[+DURATION_S], e.g. drive_stall:LF@10"
        )
    kind, _, node = head.partition(":")
    at_text, plus, dur_text = when.partition("+")
    try:
        at_s = float(at_text)
        duration = float(dur_text) if plus else None
    except ValueError:
        raise SimInputError(f"fault {quote(text)}: time and duration must be numbers of seconds") from None
    return make_fault(kind.strip().lower(), node.strip() or None, at_s, duration)


class FaultSchedule:
    """The faults of one run; queried each tick with the sim time."""

    def __init__(self, faults: list[FaultSpec] | None = None) -> None:
        self.faults: list[FaultSpec] = list(faults or [])

    def add(self, fault: FaultSpec) -> None:
        self.faults.append(fault)

    def active(self, time_s: float) -> list[FaultSpec]:
        return [f for f in self.faults if f.active(time_s)]

    def nodes_with(self, kind: str, time_s: float) -> set[str]:
        """Nodes that have an active fault of `kind` at `time_s`."""
        return {f.node for f in self.active(time_s) if f.kind == kind and f.node}

    def any_active(self, kind: str, time_s: float) -> bool:
        return any(f.kind == kind for f in self.active(time_s))
