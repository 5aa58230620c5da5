"""One running stack for procedures: the conductor holding authority and the test buddies on their own
client, started the way every campaign and wear-study stack is started."""

from __future__ import annotations

import contextlib
from typing import Any

from gateway.stack import Stack, wait_for
from procedures.api import Conductor, ProcedureFailure, TestBuddies
from procedures.client import GroundClient, GroundClientError
from wire.zenoh_auth import AuthFile

GATEWAY_ARGS = ("--silence", "5", "--pace", "--imu-wait", "5", "--authority-timeout", "20")
"""The gateway stops everything after this much wall-clock testbed silence. In lockstep a busy shared
CPU can stall the emulator past the 1 s default without anything being wrong; 5 s still catches a
dead emulator. The IMU wait is as long: an IMU packet given up on counts in the next tick, and that
run then differs from every other run of its seed (gateway stats `imu_late`). The conductor keeps its
authority for 20 s without a keepalive (default 5 s): at load 30 on two cores a starved conductor lost it
mid-test (S6.1, the console's procedure); authority only decides who may command, never whether the
rover stops (panic, deadman and silence do not depend on it), and these stacks have one conductor."""
SIM_ARGS = ("--lockstep-timeout", "5")
"""The emulator steps on without the gateway's answer after this much wall time (a missed tick: the
controllers keep their last setpoint). On a loaded machine the gateway's hold heartbeats can come
later than the 0.5 s default, and a tick the gateway never ran makes that run differ from every other
run of its seed (emulator stats `missed_ticks`); 5 s, as the gateway's silence bound."""
TESTBED_RESTARTED = "testbed restarted"
"""The reason of the gateway's fault event on a restarted testbed (gateway.tick.TESTBED_RESTARTED, which
procedures may not import: it reaches the gateway over zenoh only)."""
RESET_STEP_WALL_S = 30.0
"""Wall bound on each step of a testbed reset. The paced clock does not move while we wait, so this
only decides how long a dead or starved stack takes to fail; it never decides a tick."""


def client_options(stack: Stack) -> dict[str, Any]:
    """GroundClient options for `stack`: its rig, and the first conductor of its --auth file."""
    options: dict[str, Any] = {}
    if stack.rig is not None:
        options["rig"] = stack.rig
    if stack.auth is not None:
        options["credential"] = AuthFile.load(stack.auth).first("conductor")
    return options


class StackSession:
    """A running stack with a conductor holding authority and the test buddies on their own client."""

    def __init__(self, stack: Stack, client_id: str) -> None:
        self.stack = stack
        self.log_path = str(stack.log_path)
        options = client_options(stack)
        if "credential" in options:  # signed in, the client id is the auth file's conductor
            client_id = options["credential"].user
        self.reset_request: dict[str, Any] = {}
        """Fields the emulator reset carries besides its action (start, seed, plant: DESIGN.md
        vstb/sim/control); empty, the emulator's own start state. Monte Carlo sets each run's draw here."""
        self.conductor = Conductor.connect(stack.zenoh_port, client_id=client_id, log_path=self.log_path,
                                           **options)
        opened: list[Any] = [self.conductor]
        try:  # a session that fails half-way closes what it opened: its callers only stop the stack
            # The buddies act for the conductor (moving the anchor, faults and obstacles need the
            # authority holder, wire.keys), on their own session: the same client id.
            self.buddy_client = GroundClient(stack.zenoh_port, client_id, **options)
            opened.append(self.buddy_client)
            self.buddies = TestBuddies(self.buddy_client, log_path=self.log_path)
            self.cable_length_m = self._cable_length()
        except BaseException:
            _close_all(opened)
            raise

    def _cable_length(self) -> float:
        state = self.buddy_client.sim_control("state")
        umbilical = state.get("umbilical") or {}
        length = umbilical.get("length_m")
        if not isinstance(length, int | float):
            raise ProcedureFailure(
                "read the cable length",
                "umbilical.length_m in the emulator state",
                str(state)[:300],
                self.log_path,
            )
        return float(length)

    def reset_testbed(self) -> None:
        """Begin a new run from the testbed's defined start state, at the same tick every time.

        The emulator resets (start pose, fresh plant and nodes, sensors reseeded, tick 0); the gateway
        hears the tick go back, latches "testbed restarted" and re-baselines (the model begins a new
        run at its start pose); we reset the latch once every node has reported. Every step is a
        paced request on a held clock, so the new run starts at tick 2 with nothing moving and with
        the same state whatever ran before it (another test, another worker, wall time). Needs an
        idle rover (the gateway holds only then) and pace; ProcedureFailure when a step fails.
        """
        tc = self.conductor
        client = tc.client
        held = self._await_held("hold the clock before the reset", lambda s: True)
        restarts, last_old_tick = held["gateway"]["restarts"], held["tick"] + 1
        mark = tc.mark()
        answer = client.sim_control("reset", **self.reset_request)
        if answer.get("status") != "ok":
            raise ProcedureFailure("reset the emulator", "ok", str(answer)[:300], self.log_path)
        with contextlib.suppress(GroundClientError):  # the held tick runs; the reset applies after it
            client.advance(1)
        self._await_held("see the gateway take the testbed restart",
                         lambda s: s["gateway"]["restarts"] > restarts and s.get("testbed") == "back")
        # the old run's last telemetry, and the restart's fault event (it carries the old run's time),
        # were published before the gateway held: once both are in, nothing of the old run is still on
        # its way, and the clock and traces can start again
        self._await("see the old run's last telemetry and the restart's event",
                    lambda: (tc.telemetry or {}).get("tick") == last_old_tick and any(
                        e.get("kind") == "faulted" and e.get("reason") == TESTBED_RESTARTED
                        for e in tc.events[mark:]))
        tc.restart_clock()
        with contextlib.suppress(GroundClientError):
            client.advance(1)  # tick 0, latched: every node reports in tick 1's burst
        self._await_held("run tick 0 of the new run", lambda s: s.get("tick") == 0)
        tc.reset()  # releases tick 1; the clock holds at tick 2
        self._await("see the new run's first ticks", lambda: tc.caught_up(1))
        tc.resync_clock()
        if "plant" in self.reset_request:  # the run's cable may not be the emulator's own
            self.cable_length_m = self._cable_length()

    def repeatability_counters(self) -> dict[str, int]:
        """The counters of a run that can no longer repeat: IMU packets the gateway gave up on (`imu_late`),
        lockstep ticks the emulator stepped without the gateway (`missed_ticks`), and ticks whose
        telemetry or truth never reached the conductor (`telemetry_lost`, `truth_lost`)."""
        gateway = self.conductor.client.status().get("gateway") or {}
        stats = self.buddy_client.sim_control("state").get("stats") or {}
        return {"imu_late": int(gateway.get("imu_late", 0)),
                "missed_ticks": int(stats.get("missed_ticks", 0)),
                "telemetry_lost": self.conductor.lost["telemetry"],
                "truth_lost": self.conductor.lost["truth"]}

    def _await(self, step: str, predicate) -> None:
        if not wait_for(predicate, RESET_STEP_WALL_S):
            raise ProcedureFailure(step, f"within {RESET_STEP_WALL_S:.0f} s (wall)", "not yet", self.log_path)

    def _await_held(self, step: str, also) -> dict[str, Any]:
        """The gateway's status once it holds the clock and `also(status)` holds."""
        seen: list[dict[str, Any]] = []

        def held() -> bool:
            try:
                status = self.conductor.client.status()
            except GroundClientError:
                return False
            seen[:] = [status]
            return bool(status.get("held")) and bool(also(status))

        if not wait_for(held, RESET_STEP_WALL_S, interval_s=0.05):
            last = seen[0] if seen else {}
            raise ProcedureFailure(step, "the gateway holding the clock",
                                   f"held {last.get('held')}, testbed {last.get('testbed')}, "
                                   f"tick {last.get('tick')}", self.log_path)
        return seen[0]

    def alive(self) -> bool:
        return all(self.stack.alive().values())

    def close(self) -> float:
        """Close the clients and stop the stack; the sim time it reached."""
        sim_s = self.conductor.sim_time_s or 0.0
        _close_all([self.conductor, self.buddy_client])
        self.stack.stop()
        return sim_s


def _close_all(clients: list[Any]) -> None:
    """Close each of `clients` (a Conductor gives its authority back), whatever the others do: the
    stack may be dead already, and the rest still must close."""
    for client in clients:
        with contextlib.suppress(Exception):
            client.close()
