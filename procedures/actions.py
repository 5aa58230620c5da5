"""The steps a matrix may put around a test's command (`setup`, `during`, `teardown`), as one registry.

`ACTIONS` maps each action name to its fields (each one's kind, whether it is required, its unit and
sign or its choices) and to the function that performs it on a running stack. The matrix loader
checks every field against it, so a bad value is rejected before any stack starts, and the campaign
runs actions through `perform`; a new action is one entry. Points (`at`, `to`) are in the rover frame
at the start of the test.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from firmware_model.commands import COMMAND_SPECS
from procedures.api import REPLY_OUTCOMES, ProcedureFailure
from procedures.cases import Action
from procedures.frames import Pose, RoverPoint, SitePoint, rover_to_site
from procedures.session import StackSession

COMMAND_TIMEOUT_SIM_S = 30.0
"""Sim-time budget for a `command` action to complete (a mode switch or a short setup drive)."""
HAZARD_SETTLE_S = 0.5
"""Sim time after adding an obstacle, so the hazcams' report reaches the model before the command."""
ANCHOR_SETTLE_S = 0.5
"""Sim time after walking the anchor: it moves at the next tick, and the umbilical status follows."""

Performer = Callable[[StackSession, dict[str, Any], Pose, list[str]], None]
"""perform(session, params, start_truth, notes): do the step; append what the report should say."""


@dataclass(frozen=True)
class Field:
    """One field an action takes: the TOML value the matrix must give for it (checked at load)."""

    kind: Literal["number", "point", "name", "table"]
    """`number`: finite, not a boolean; `point`: [x, y] m in the rover frame at the start of the test;
    `name`: a non-empty string; `table`: a TOML table."""
    required: bool = False
    unit: str = ""
    """For a number: what it counts, as the error message says it ("metres", "sim seconds")."""
    sign: Literal["", ">= 0", "> 0"] = ""
    """For a number: the sign it must have; empty for any finite number."""
    choices: tuple[str, ...] = ()
    """For a name: the only values allowed; empty for any."""


@dataclass(frozen=True)
class ActionSpec:
    """One action: the fields a matrix may give it, and what it does."""

    fields: dict[str, Field]
    perform: Performer


def _command(session: StackSession, p: dict[str, Any], start_truth: Pose, notes: list[str]) -> None:
    tc = session.conductor
    reply = tc.send_and_assert(p["command"], p.get("args", {}), outcome=p.get("outcome", "accepted"))
    if reply.accepted and reply.command_id is not None:
        tc.await_completion(reply.command_id, timeout_sim_s=COMMAND_TIMEOUT_SIM_S, expect="completed")


def _add_obstacle(session: StackSession, p: dict[str, Any], start_truth: Pose, notes: list[str]) -> None:
    tc = session.conductor
    at = rover_to_site(p["at"], start_truth)
    answer = session.buddy_client.sim_control("add_obstacle", x=at.x, y=at.y, radius=float(p["radius_m"]))
    if answer.get("status") != "ok":
        raise ProcedureFailure("add an obstacle", "ok", str(answer), tc.log_path)
    tc.wait_sim_s(HAZARD_SETTLE_S)


def _inject_fault(session: StackSession, p: dict[str, Any], start_truth: Pose, notes: list[str]) -> None:
    tc = session.conductor
    request: dict[str, Any] = {"kind": p["fault"]}
    if p.get("node"):
        request["node"] = p["node"]
    if p.get("duration_s") is not None:
        request["duration_s"] = float(p["duration_s"])
    answer = session.buddy_client.sim_control("inject_fault", **request)
    if answer.get("status") != "ok":
        raise ProcedureFailure(f"inject fault {request}", "ok", str(answer), tc.log_path)
    notes.append(f"fault {p['fault']} injected at sim {tc.sim_time_s}")


def walk_anchor(session: StackSession, p: dict[str, Any], start_truth: Pose) -> None:
    """The test buddies walk the umbilical's anchor: to the rover (no field), straight behind it leaving
    `slack_m` of cable, `behind_m` behind it, `to` a point, or `away_m` further from the rover."""
    tc = session.conductor
    now = tc.truth_pose()
    length = session.cable_length_m
    if "slack_m" in p:
        anchor = rover_to_site(RoverPoint(-(length - float(p["slack_m"])), 0.0), now)
    elif "behind_m" in p:
        anchor = rover_to_site(RoverPoint(-float(p["behind_m"]), 0.0), now)
    elif "to" in p:
        anchor = rover_to_site(p["to"], start_truth)
    elif "away_m" in p:
        state = session.buddy_client.sim_control("state")
        ax, ay = state.get("anchor") or (now.x, now.y)
        dx, dy = ax - now.x, ay - now.y
        norm = math.hypot(dx, dy)
        ux, uy = (dx / norm, dy / norm) if norm > 1e-6 else (-math.cos(now.heading), -math.sin(now.heading))
        anchor = SitePoint(ax + ux * float(p["away_m"]), ay + uy * float(p["away_m"]))
    else:
        anchor = now.position
    session.buddies.walk_umbilical_to(anchor)
    tc.wait_sim_s(ANCHOR_SETTLE_S)


def _walk_umbilical(session: StackSession, p: dict[str, Any], start_truth: Pose, notes: list[str]) -> None:
    walk_anchor(session, p, start_truth)
    notes.append(f"anchor walked ({p or 'to the rover'}) at sim {session.conductor.sim_time_s}")


def _press_panic(session: StackSession, p: dict[str, Any], start_truth: Pose, notes: list[str]) -> None:
    answer = session.buddies.press_panic()
    notes.append(f"panic pressed by a test buddy, latched at sim {answer.get('time_s')}")


def _reset(session: StackSession, p: dict[str, Any], start_truth: Pose, notes: list[str]) -> None:
    session.conductor.reset()


def _wait(session: StackSession, p: dict[str, Any], start_truth: Pose, notes: list[str]) -> None:
    session.conductor.wait_sim_s(float(p["duration_s"]))


_METRES_AT_LEAST_0 = Field("number", unit="metres", sign=">= 0")

ACTIONS: dict[str, ActionSpec] = {
    "command": ActionSpec(
        {
            "command": Field("name", required=True, choices=tuple(COMMAND_SPECS)),
            "args": Field("table"),
            "outcome": Field("name", choices=REPLY_OUTCOMES),
        },
        _command,
    ),
    "add_obstacle": ActionSpec(
        {
            "at": Field("point", required=True),
            "radius_m": Field("number", required=True, unit="metres", sign="> 0"),
        },
        _add_obstacle,
    ),
    "inject_fault": ActionSpec(
        {  # the fault kinds and nodes are the emulator's: it names a wrong one when asked to inject it
            "fault": Field("name", required=True),
            "node": Field("name"),
            "duration_s": Field("number", unit="sim seconds", sign="> 0"),
        },
        _inject_fault,
    ),
    "walk_umbilical": ActionSpec(
        {
            "slack_m": _METRES_AT_LEAST_0,
            "to": Field("point"),
            "behind_m": _METRES_AT_LEAST_0,
            "away_m": _METRES_AT_LEAST_0,
        },
        _walk_umbilical,
    ),
    "press_panic": ActionSpec({}, _press_panic),
    "reset": ActionSpec({}, _reset),
    "wait": ActionSpec({"duration_s": Field("number", required=True, unit="sim seconds", sign="> 0")}, _wait),
}
"""Every action of `setup`, `during` and `teardown`. `during` entries add `at_s` (sim seconds after the
command was accepted)."""


def perform(action: Action, session: StackSession, start_truth: Pose, notes: list[str]) -> None:
    """Do one action of a test on its stack (`start_truth`: the truth pose the test's points are
    relative to); what the report should say is appended to `notes`. It starts on the settled held
    tick, so a request to the emulator (a fault "now") lands on the same tick in every run."""
    session.conductor.settle()
    ACTIONS[action.action].perform(session, action.params, start_truth, notes)
