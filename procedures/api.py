"""The test conductor's procedure API: send, await, assert, with every timeout in sim time.

In the spirit of F Prime's IntegrationTestAPI (`send_and_assert_command`, `await_event` with
predicates over a history) and ArduPilot's autotest (one waiting primitive under every wait,
typed timeout errors). A `Conductor` keeps histories of what the gateway and the emulator
publish, and every wait goes through `Conductor.wait_until`, which measures the timeout on the
testbed clock (`time_s` of telemetry and truth) and keeps a wall-clock safety net in case the
testbed stops ticking. Every failure is a `ProcedureFailure` (a `ProcedureError` and an
`AssertionError`) whose message says what was expected, what was seen, and where the log is, so it
reads well in pytest and in a report.

    with Conductor.connect(stack.zenoh_port, log_path=stack.log_path) as tc:
        tc.send_and_assert("NAV_GOAL", {"x_m": 3.0, "y_m": 1.0})
        reply = tc.send_and_assert("ARC_TO", {"arc_length_m": 4.0, "waydisc_m": 0.0})
        tc.await_completion(reply.command_id, timeout_sim_s=200.0)
        tc.assert_pointing(SitePoint(3.0, 1.0), end="front", tol_rad=0.03)
"""

from __future__ import annotations

import bisect
import contextlib
import math
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

from firmware_model.geometry import CONTROL_TICK_S, wrap_angle
from procedures.client import CommandReply, GroundClient, GroundClientError
from procedures.errors import ProcedureArgumentError, ProcedureError
from procedures.frames import Pose, SitePoint, pointing_error_rad

T = TypeVar("T")

DEFAULT_TIMEOUT_SIM_S = 60.0
STALL_WALL_S = 20.0
"""Wall seconds without any sim-time progress after which a wait gives up: the testbed is not ticking."""
WALL_PER_SIM = 20.0
"""Wall-clock safety net of a wait: this many wall seconds per sim second (plus STALL_WALL_S)."""
POLL_WALL_S = 0.05
FIRST_POLL_WALL_S = 0.002
"""`settle`'s first pause between status requests (s), doubled up to POLL_WALL_S: an idle rover's clock
holds at the next SYNC, a tick away (a few ms at the speed of the physics)."""
PACE_IDLE_WALL_S = 0.1
"""Under pace: wall seconds without sim-time progress after which a wait asks whether the gateway holds."""
PACE_ADVANCE_TICKS = 1
"""Under pace: ticks a wait releases at a time from a held (idle) testbed. One, so the wait's condition
sees every tick's state, as it would unpaced: released several at a time, a wait sees only the last of
them, and a time it reads (a stop, an ending) comes out late by the ticks it skipped."""
BULK_TICK_MARGIN = 0.01
"""Ticks of slack when wait_sim_s counts the ticks it can release at once: a duration a whole number of
ticks long, with float rounding, is not taken for one more."""
PACE_CATCH_UP_WALL_S = STALL_WALL_S
"""Under pace: wall bound on waiting for the held tick's telemetry, truth and events. Never advance
without them: a wait that advanced past a tick it had not seen would read a different state in each run
(the same seed must give the same run), so a stream that stays behind this long fails the wait instead.
Events count too: zenoh calls each subscriber back on its own thread, so under load a command's ending
can come in after later ticks' telemetry; a wait for it that advanced meanwhile ended ticks later."""
STOPPED_RATE_RAD_S = 0.005
"""A wheel turning slower than this has stopped: 3% of the VSTB top wheel rate (0.168 rad/s), above the
encoder-rate jitter of a braked wheel on the physics plant (about 0.003 rad/s)."""
ENDINGS = ("completed", "faulted", "rejected")
"""Event kinds that end a command."""
REPLY_OUTCOMES: tuple[str, ...] = ("accepted", "rejected")
"""The gateway's immediate answers to a command, as `send_and_assert` asserts them."""


# ---- failures -------------------------------------------------------------------------


class ProcedureFailure(ProcedureError, AssertionError):
    """A procedure step failed: what was expected, what was seen, and where the log is."""

    def __init__(self, step: str, expected: str, seen: str, log_path: str | None) -> None:
        self.step = step
        self.expected = expected
        self.seen = seen
        self.log_path = log_path
        super().__init__(f"{step}: expected {expected}; seen {seen}; log: {log_path or 'not recorded'}")


class CommandOutcomeError(ProcedureFailure):
    """A command was accepted when it should have been rejected, or the other way round, or faulted."""


class PoseAssertionError(ProcedureFailure):
    """The rover is not where (or not pointing where) the procedure expected."""


class MotionAssertionError(ProcedureFailure):
    """The rover moved when it should not have (or the other way round)."""


class WaitTimeout(ProcedureFailure):
    """A wait ran out of time. `SimTimeout` and `WallClockTimeout` say which clock ran out."""


class SimTimeout(WaitTimeout):
    """The condition did not hold within the allowed sim time."""


class WallClockTimeout(WaitTimeout):
    """The testbed stopped ticking (no sim-time progress), or the wall-clock safety net ran out."""


# ---- values ---------------------------------------------------------------------------


def pose_from_telemetry(telemetry: dict[str, Any]) -> Pose:
    """The onboard estimate out of one vstb/telemetry message."""
    pose = telemetry["pose"]
    return Pose(float(pose["x"]), float(pose["y"]), float(pose["heading"]))


def pose_from_truth(truth: dict[str, Any]) -> Pose:
    """The emulator's ground truth out of one vstb/sim/truth message."""
    return Pose(float(truth["x"]), float(truth["y"]), float(truth["heading"]))


# ---- the conductor --------------------------------------------------------------------


class Conductor:
    """The test conductor: one GroundClient plus histories, waits and assertions.

    Events are kept in arrival order; `mark()` returns the current position so a later
    `await_event(start=mark)` only looks at what came after. `send_and_assert` sets the mark
    itself just before sending, as F Prime's API does with its histories.
    """

    def __init__(self, client: GroundClient, log_path: str | None = None, owns_client: bool = False) -> None:
        self.client = client
        self.log_path = log_path
        self._owns_client = owns_client
        self._cond = threading.Condition()
        self.events: list[dict[str, Any]] = []
        self.telemetry: dict[str, Any] | None = None
        self.truth: dict[str, Any] | None = None
        self.sim_time_s: float | None = None
        self.truth_trace: list[tuple[float, float, float, float]] = []
        """Every truth sample as (time_s, x, y, heading), for path lengths and wheel-track plots."""
        self.rate_trace: list[tuple[float, float]] = []
        """Every telemetry sample's (time_s, largest |wheel rate| rad/s), when telemetry carries rates."""
        self.wheel_trace: list[tuple[float, float]] = []
        """Every telemetry sample's (time_s, wheel_deg): the six-wheel rotation counter from the encoders."""
        self.lost: dict[str, int] = {"telemetry": 0, "truth": 0}
        """Ticks whose telemetry or truth never reached us (a gap in the tick numbers of a stream): what
        we judged is not all the run showed, so the campaign counts the test as not repeatable."""
        self._last_tick: dict[str, int | None] = {"telemetry": None, "truth": None}
        self._event_mark = 0
        self.event_seq: int | None = None
        """The highest event number (`seq`, the gateway numbers its events) heard so far."""
        self.paced = False
        """True once authority was taken with pace: idle sim time then advances on our requests."""
        self.stall_wall_s = STALL_WALL_S
        self.wall_per_sim = WALL_PER_SIM
        client.on_event(self._on_event)
        client.on_telemetry(self._on_telemetry)
        client.on_truth(self._on_truth)
        client.on_authority_lost(self._on_authority_lost)
        self._event_floor = self._published_events()
        """Events up to this number were published before we subscribed: never waited for. None when
        the gateway did not answer (then nothing is waited for until an event is heard)."""

    @classmethod
    def connect(
        cls,
        zenoh_port: int,
        client_id: str = "conductor",
        log_path: str | None = None,
        take_authority: bool = True,
        pace: bool = True,
        **client_options: Any,
    ) -> Conductor:
        """Connect to the gateway on `zenoh_port`, wait for telemetry, and by default take authority
        with pace (the same seed then gives the same ticks: see `take_authority`). `client_options`
        go to GroundClient (rig, credential, zenoh_config)."""
        client = GroundClient(zenoh_port, client_id, **client_options)
        conductor = cls(client, log_path=log_path, owns_client=True)
        try:
            if take_authority and pace:  # a gateway started paced (--pace) ticks only once we advance it
                conductor.take_authority(pace=True)
            conductor.wait_for_telemetry()
            if take_authority and not pace:
                conductor.take_authority(pace=False)
        except BaseException:
            conductor.close()
            raise
        return conductor

    # ---- history callbacks (zenoh threads) -------------------------------------------

    def _advance_time(self, message: dict[str, Any]) -> None:
        time_s = message.get("time_s")
        if isinstance(time_s, (int, float)) and (self.sim_time_s is None or time_s > self.sim_time_s):
            self.sim_time_s = float(time_s)

    def _count_gap(self, stream: str, message: dict[str, Any]) -> None:
        """(Lock held) count the ticks a stream skipped; a tick that goes back is a reset testbed."""
        tick = message.get("tick")
        if not isinstance(tick, int) or isinstance(tick, bool):
            return
        last = self._last_tick[stream]
        if last is not None and tick > last + 1:
            self.lost[stream] += tick - last - 1
        self._last_tick[stream] = tick

    def _on_event(self, event: dict[str, Any]) -> None:
        with self._cond:
            self.events.append(event)
            seq = event.get("seq")
            if isinstance(seq, int) and not isinstance(seq, bool) and (self.event_seq is None
                                                                        or seq > self.event_seq):
                self.event_seq = seq
            self._advance_time(event)
            self._cond.notify_all()

    def _on_telemetry(self, telemetry: dict[str, Any]) -> None:
        with self._cond:
            self._count_gap("telemetry", telemetry)
            self.telemetry = telemetry
            rates = _drive_rates(telemetry)
            if rates and isinstance(telemetry.get("time_s"), (int, float)):
                self.rate_trace.append((float(telemetry["time_s"]), max(abs(rate) for rate in rates)))
            wear = telemetry.get("wear") or {}
            if isinstance(telemetry.get("time_s"), (int, float)) and isinstance(
                wear.get("wheel_deg"), (int, float)
            ):
                self.wheel_trace.append((float(telemetry["time_s"]), float(wear["wheel_deg"])))
            self._advance_time(telemetry)
            self._cond.notify_all()

    def _on_truth(self, truth: dict[str, Any]) -> None:
        with self._cond:
            self._count_gap("truth", truth)
            self.truth = truth
            with contextlib.suppress(KeyError, TypeError, ValueError):
                self.truth_trace.append(
                    (float(truth["time_s"]), float(truth["x"]), float(truth["y"]), float(truth["heading"]))
                )
            self._advance_time(truth)
            self._cond.notify_all()

    def _on_authority_lost(self, _reason: str) -> None:
        with self._cond:
            self._cond.notify_all()  # a wait in progress raises AuthorityLostError at once

    @property
    def authority_lost(self) -> str | None:
        """Why the authority this conductor held was lost (client.authority_lost), None while held."""
        return self.client.authority_lost

    # ---- the one wait primitive ------------------------------------------------------

    def wait_until(
        self,
        description: str,
        condition: Callable[[], T | None],
        timeout_sim_s: float = DEFAULT_TIMEOUT_SIM_S,
        seen: Callable[[], str] | None = None,
        held: tuple[int, float, int | None] | None = None,
    ) -> T:
        """Wait until `condition()` returns something other than None or False, and return it.

        The timeout is in sim time, measured from the testbed clock at the start of the wait.
        Safety nets on the wall clock: no sim-time progress for `stall_wall_s`, or more than
        `wall_per_sim` x timeout_sim_s + `stall_wall_s` in all, raises WallClockTimeout. `seen()`
        describes the last state for the failure message. Under pace, when sim time has not moved
        for PACE_IDLE_WALL_S and the gateway holds (idle rover), the wait advances the testbed by
        PACE_ADVANCE_TICKS at a time, each once the condition has seen the previous tick, instead of
        waiting on the wall clock; a wait whose condition is not met at once asks whether the clock is
        held right away (one status request), so one that begins on a held clock (after a reset, after a
        command ended) starts advancing without watching it idle first. `held` (settle's or an advance's:
        the last tick run, when, the last event) says the clock is held already.
        """
        describe = seen or self._describe_state  # AuthorityLostError once the held authority is lost
        wall_start = time.monotonic()
        wall_limit = wall_start + self.stall_wall_s + self.wall_per_sim * timeout_sim_s
        with self._cond:
            sim_start = self.sim_time_s
            last_progress_wall = wall_start
            last_sim = sim_start
            last_pace_wall = wall_start
            first_look = held is None  # a wait that begins on a held clock need not watch it idle first
            while True:
                result = condition()
                if result is not None and result is not False:
                    return result
                self.client.check_authority()  # AuthorityLostError: no wait goes on without authority
                now_sim = self.sim_time_s
                now_wall = time.monotonic()
                if now_sim is not None and now_sim != last_sim:
                    last_sim = now_sim
                    last_progress_wall = now_wall
                    if sim_start is None:
                        sim_start = now_sim
                if sim_start is not None and now_sim is not None and now_sim - sim_start > timeout_sim_s:
                    raise SimTimeout(
                        description,
                        f"within {timeout_sim_s:.1f} s of sim time",
                        f"nothing after {now_sim - sim_start:.1f} s of sim time; {describe()}",
                        self.log_path,
                    )
                if now_wall - last_progress_wall > self.stall_wall_s:
                    raise WallClockTimeout(
                        description,
                        "the testbed clock to advance",
                        f"no sim-time progress for {now_wall - last_progress_wall:.1f} s of wall time "
                        f"(sim time stuck at {now_sim}); {describe()}",
                        self.log_path,
                    )
                if now_wall > wall_limit:
                    raise WallClockTimeout(
                        description,
                        f"within {timeout_sim_s:.1f} s of sim time "
                        f"(wall safety net {wall_limit - wall_start:.0f} s)",
                        f"{now_wall - wall_start:.1f} s of wall time passed; {describe()}",
                        self.log_path,
                    )
                if self.paced:  # held: (tick before the held one, since when), from status or advance
                    idle_wall = min(now_wall - last_progress_wall, now_wall - last_pace_wall)
                    if held is None and (first_look or idle_wall > PACE_IDLE_WALL_S):
                        first_look = False
                        last_pace_wall = now_wall
                        held = self._unlocked(self._held_after)
                        continue
                    # checked under the lock right after condition(): it has seen what we wait for
                    if held is not None and self._caught_up(held[0], unheard_ok=True) and \
                            self._events_in(held[2]):
                        held = self._unlocked(self._advance_one)
                        last_pace_wall = time.monotonic()
                        continue
                    if held is not None and now_wall - held[1] > PACE_CATCH_UP_WALL_S:
                        raise WallClockTimeout(
                            description,
                            f"the telemetry of tick {held[0]}, the truth of tick {held[0] + 1} and "
                            f"event {held[2]}",
                            f"not in after {now_wall - held[1]:.1f} s of wall time (heard event "
                            f"{self.event_seq}); {describe()}",
                            self.log_path,
                        )
                self._cond.wait(POLL_WALL_S)

    def _unlocked(self, query: Callable[[], T]) -> T:
        """Run a query without our lock: its reply and our subscriber callbacks need it."""
        self._cond.release()
        try:
            return query()
        finally:
            self._cond.acquire()

    def _held_after(self) -> tuple[int, float, int | None] | None:
        """(last tick run, now, last event published) if the gateway holds the next tick (pace, idle
        rover), else None."""
        try:
            status = self.client.status()
        except GroundClientError:  # a slow answer: the stall safety net decides
            return None
        last_tick = status.get("tick")
        if not (status.get("held") and isinstance(last_tick, int)):
            return None
        return last_tick, time.monotonic(), _event_seq_of(status)

    def _advance_one(self) -> tuple[int, float, int | None] | None:
        """Release PACE_ADVANCE_TICKS held ticks; like _held_after for the tick after them."""
        return self._advance(PACE_ADVANCE_TICKS)

    def _advance(self, ticks: int) -> tuple[int, float, int | None] | None:
        """Release `ticks` held ticks; like _held_after for the tick after them."""
        try:
            reply = self.client.advance(ticks)
        except GroundClientError:
            return None
        ok = reply.get("status") == "ok" and reply.get("held") and isinstance(reply.get("tick"), int)
        return (reply["tick"], time.monotonic(), _event_seq_of(reply)) if ok else None

    def _published_events(self) -> int | None:
        """The number of the gateway's last published event now (0 when it numbers none), None when
        it does not answer."""
        try:
            return _event_seq_of(self.client.status()) or 0
        except GroundClientError:
            return None

    def _events_in(self, published: int | None) -> bool:
        """(Lock held) every event up to number `published` (a status or advance reply's) is in, so a
        wait's condition on events saw this tick's before we advance. None: the gateway numbers none.
        Without a floor (the gateway did not answer at start) nothing is waited for until one is heard."""
        if published is None:
            return True
        if self._event_floor is None and self.event_seq is None:
            return True
        return max(self.event_seq or 0, self._event_floor or 0) >= published

    def _caught_up(self, last_tick: int, unheard_ok: bool = False) -> bool:
        """(Lock held) the telemetry of `last_tick` and the truth of the held tick after it are in, so
        the wait's condition saw them before we advance: the same advances in every run of a seed.
        `unheard_ok`: a stream not heard at all yet is not waited for (what it published before we
        subscribed is gone for good: a conductor that connects to a stack that already ticked)."""
        seen_tel = (self.telemetry or {}).get("tick")
        seen_truth = (self.truth or {}).get("tick")
        unheard = unheard_ok or last_tick < 0
        telemetry_ok = seen_tel >= last_tick if isinstance(seen_tel, int) else unheard
        truth_ok = seen_truth >= last_tick + 1 if isinstance(seen_truth, int) else unheard
        return telemetry_ok and truth_ok

    def _describe_state(self) -> str:
        parts = [f"sim time {self.sim_time_s}"]
        if self.telemetry is not None:
            parts.append(f"estimate {pose_from_telemetry(self.telemetry)}")
            parts.append(f"active {self.telemetry.get('active')}")
            if self.telemetry.get("faults"):
                parts.append(f"faults {self.telemetry.get('faults')}")
        if self.truth is not None:
            parts.append(f"truth {pose_from_truth(self.truth)}")
        if self.events:
            parts.append(f"last event {_event_str(self.events[-1])}")
        return ", ".join(parts)

    def wait_for_telemetry(self, timeout_sim_s: float = 30.0) -> dict[str, Any]:
        """Wait until both the gateway's telemetry and the emulator's truth have been heard."""
        self.wait_until(
            "wait for telemetry and truth",
            lambda: self.telemetry is not None and self.truth is not None,
            timeout_sim_s,
        )
        assert self.telemetry is not None
        return self.telemetry

    def settle(self) -> tuple[int, float, int | None] | None:
        """Under pace with the clock held: wait until the held tick's telemetry and truth are in, so what
        is read next (the sim time, a pose) is the same in every run, not whichever message came first;
        the held clock (last tick run, when, last event: as `wait_until` takes it). Elsewhere (unpaced,
        or a rover driving) nothing to wait for: None."""
        if not self.paced:
            return None
        deadline = time.monotonic() + PACE_CATCH_UP_WALL_S
        pause_s = FIRST_POLL_WALL_S
        while True:  # an idle rover's clock holds at the next SYNC, which may be on its way
            try:
                status = self.client.status()
            except GroundClientError:
                status = {}
            if status.get("held") and isinstance(status.get("tick"), int):
                held = (int(status["tick"]), time.monotonic(), _event_seq_of(status))
                break
            if status.get("pace") is not True:
                return None  # a gateway not pacing (realtime, or pace turned off): nothing will hold
            if (status.get("active") or status.get("queue")) and not status.get("hold_busy"):
                return None  # driving, unheld: nothing repeatable to settle on
            if time.monotonic() > deadline:
                raise WallClockTimeout("settle on the held tick", "the gateway to hold an idle rover's clock",
                                       f"status {str(status)[:200]}", self.log_path)
            time.sleep(pause_s)
            pause_s = min(2.0 * pause_s, POLL_WALL_S)
        with self._cond:
            while not (self._caught_up(held[0]) and self._events_in(held[2])):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise WallClockTimeout(
                        "settle on the held tick",
                        f"the telemetry of tick {held[0]}, the truth of tick {held[0] + 1} and event "
                        f"{held[2]} (heard {self.event_seq})",
                        f"not in after {PACE_CATCH_UP_WALL_S:.0f} s of wall time; {self._describe_state()}",
                        self.log_path,
                    )
                self._cond.wait(min(remaining, POLL_WALL_S))
        return held

    def wait_sim_s(self, duration_sim_s: float) -> None:
        """Let `duration_sim_s` of testbed time pass (from the held tick, under pace).

        From a held clock whose sim time moves CONTROL_TICK_S a tick, the ticks before the last one the
        wait can end on are released in one advance (none of them can end it): the same ticks run, at one
        ground request instead of one a tick; the last ones go one at a time as in any wait."""
        held = self.settle()
        with self._cond:
            start = self.sim_time_s
        certainly_short = math.ceil(duration_sim_s / CONTROL_TICK_S - BULK_TICK_MARGIN) - 1
        if held is not None and start is not None and certainly_short >= 1 and \
                math.isclose(start, (held[0] + 1) * CONTROL_TICK_S, abs_tol=1e-6):  # a clock of that tick
            held = self._advance(certainly_short)
        self.wait_until(
            f"let {duration_sim_s:.2f} s of sim time pass",
            lambda: (
                self.sim_time_s is not None
                and start is not None
                and self.sim_time_s - start >= duration_sim_s
            ),
            duration_sim_s + 5.0,
            held=held,
        )

    # ---- poses -----------------------------------------------------------------------

    def estimate(self) -> Pose:
        """The onboard pose estimate from the latest telemetry (site frame)."""
        with self._cond:
            if self.telemetry is None:
                raise PoseAssertionError("read the estimate", "telemetry", "none yet", self.log_path)
            return pose_from_telemetry(self.telemetry)

    def truth_pose(self) -> Pose:
        """The emulator's ground-truth pose from the latest truth message (site frame)."""
        with self._cond:
            if self.truth is None:
                raise PoseAssertionError("read the truth pose", "truth", "none yet", self.log_path)
            return pose_from_truth(self.truth)

    def pose(self, source: str = "truth") -> Pose:
        """`truth` (what the rover did) or `estimate` (what the rover believes)."""
        return self.truth_pose() if source == "truth" else self.estimate()

    # ---- authority, commands ---------------------------------------------------------

    def take_authority(self, pace: bool = True) -> None:
        """Take command authority or fail saying who holds it. With `pace` the testbed clock waits
        while the rover is idle and moves only on our requests (a command, `wait_until` advancing),
        so a command lands on the same tick in every run of a seed; accepted commands are answered
        one tick later."""
        reply = self.client.take_authority(pace=pace)
        if reply.status != "granted":
            raise CommandOutcomeError(
                "take command authority",
                "granted",
                f"{reply.status} (holder {reply.holder}) {reply.reason}".strip(),
                self.log_path,
            )
        self.paced = pace

    def hold_while_busy(self, on: bool) -> None:
        """Under pace: hold the clock while a command runs too (on), or only while idle (off). Turn it
        on before a command whose mid-command steps must land on repeatable ticks; waits then advance
        the clock themselves, a tick at a time."""
        if not self.paced:
            raise ProcedureArgumentError("hold_while_busy needs pace (take authority with pace=True)")
        answer = self.client.set_pace(True, hold_busy=on)
        if answer.get("status") != "ok" or answer.get("pace") is not True:
            raise CommandOutcomeError(f"set pace with hold_busy={on}", "ok", str(answer)[:300], self.log_path)

    def release_authority(self) -> None:
        self.paced = False
        self.client.release_authority()

    def mark(self) -> int:
        """The current position in the event history, for `await_event(start=...)`."""
        with self._cond:
            return len(self.events)

    def send(self, command: str, args: dict[str, Any] | None = None) -> CommandReply:
        """Send a command without asserting its outcome; the event mark moves to just before it."""
        with self._cond:
            self._event_mark = len(self.events)
        return self.client.command(command, args or {})

    def send_and_assert(
        self,
        command: str,
        args: dict[str, Any] | None = None,
        outcome: str = "accepted",
        reason_contains: str | None = None,
    ) -> CommandReply:
        """Send a command and assert the gateway's immediate answer (accepted or rejected, and why)."""
        if outcome not in REPLY_OUTCOMES:
            raise ProcedureArgumentError(
                f"outcome must be one of {', '.join(REPLY_OUTCOMES)}, not {outcome!r}")
        reply = self.send(command, args)
        step = f"send {command} {args or {}}"
        if reply.status != outcome:
            raise CommandOutcomeError(step, outcome, f"{reply.status} {reply.reason}".strip(), self.log_path)
        if reason_contains is not None and reason_contains.lower() not in reply.reason.lower():
            raise CommandOutcomeError(
                step,
                f"{outcome} with a reason containing {reason_contains!r}",
                f"{reply.status} with reason {reply.reason!r}",
                self.log_path,
            )
        return reply

    # ---- events ----------------------------------------------------------------------

    def await_event(
        self,
        predicate: Callable[[dict[str, Any]], bool] | None = None,
        *,
        kind: str | tuple[str, ...] | None = None,
        command_id: int | None = None,
        timeout_sim_s: float = DEFAULT_TIMEOUT_SIM_S,
        start: int | None = None,
    ) -> dict[str, Any]:
        """Wait for the first event at or after `start` (default: the last send's mark) that matches.

        Matches `kind` (one or several), `command_id` and `predicate`, all that are given.
        """
        first = self._event_mark if start is None else start
        kinds = (kind,) if isinstance(kind, str) else kind

        def matches(event: dict[str, Any]) -> bool:
            if kinds is not None and event.get("kind") not in kinds:
                return False
            if command_id is not None and event.get("command_id") != command_id:
                return False
            return predicate is None or bool(predicate(event))

        def found() -> dict[str, Any] | None:
            for event in self.events[first:]:
                if matches(event):
                    return event
            return None

        wanted = (
            ", ".join(
                part
                for part in (
                    f"kind {'/'.join(kinds)}" if kinds else "",
                    f"command_id {command_id}" if command_id is not None else "",
                    "matching the predicate" if predicate is not None else "",
                )
                if part
            )
            or "any"
        )
        return self.wait_until(
            f"await event ({wanted})",
            found,
            timeout_sim_s,
            seen=lambda: (
                "events since the mark: "
                + ("; ".join(_event_str(e) for e in self.events[first:][-6:]) or "none")
            ),
        )

    def await_completion(
        self,
        command_id: int,
        timeout_sim_s: float = DEFAULT_TIMEOUT_SIM_S,
        expect: str | None = "completed",
        reason_contains: str | None = None,
    ) -> dict[str, Any]:
        """Wait for command `command_id` to end; assert it ended as `expect`.

        Endings are `completed` (with the termination reason), `faulted` (with the fault) and
        `rejected` (accepted, then refused when it came to start). `expect=None` returns any
        ending without asserting. `reason_contains` checks the ending's reason.
        """
        event = self.await_event(kind=ENDINGS, command_id=command_id, timeout_sim_s=timeout_sim_s, start=0)
        step = f"await the end of command {command_id}"
        if expect is not None and event.get("kind") != expect:
            raise CommandOutcomeError(step, expect, _event_str(event), self.log_path)
        reason = str(event.get("reason") or "")
        if reason_contains is not None and reason_contains.lower() not in reason.lower():
            raise CommandOutcomeError(
                step,
                f"{expect or 'an ending'} with a reason containing {reason_contains!r}",
                _event_str(event),
                self.log_path,
            )
        return event

    def await_idle(self, timeout_sim_s: float = DEFAULT_TIMEOUT_SIM_S) -> None:
        """Wait until the gateway reports no active command and an empty queue."""
        self.wait_until(
            "await no active command",
            lambda: (
                self.telemetry is not None
                and not self.telemetry.get("active")
                and not self.telemetry.get("queue")
            ),
            timeout_sim_s,
        )

    # ---- assertions ------------------------------------------------------------------

    def assert_pose(
        self,
        x: float | None = None,
        y: float | None = None,
        heading: float | None = None,
        tol_m: float = 0.05,
        tol_rad: float = math.radians(2.0),
        source: str = "truth",
    ) -> Pose:
        """Assert the rover's pose (truth by default, or the estimate) within tolerances; return it."""
        pose = self.pose(source)
        errors = []
        if x is not None and abs(pose.x - x) > tol_m:
            errors.append(f"x off by {pose.x - x:+.3f} m")
        if y is not None and abs(pose.y - y) > tol_m:
            errors.append(f"y off by {pose.y - y:+.3f} m")
        if heading is not None and abs(wrap_angle(pose.heading - heading)) > tol_rad:
            errors.append(f"heading off by {math.degrees(wrap_angle(pose.heading - heading)):+.2f} deg")
        if errors:
            wanted = (("x", x), ("y", y), ("heading", heading))
            want = ", ".join(f"{name}={value:.3f}" for name, value in wanted if value is not None)
            raise PoseAssertionError(
                f"assert {source} pose",
                f"{want} within {tol_m} m / {math.degrees(tol_rad):.2f} deg",
                f"{pose}: {', '.join(errors)}",
                self.log_path,
            )
        return pose

    def assert_pointing(
        self,
        goal: SitePoint,
        end: str = "front",
        tol_rad: float = math.radians(2.0),
        source: str = "truth",
    ) -> float:
        """Assert the front (or rear) points at the site-frame goal within `tol_rad`; return the error."""
        pose = self.pose(source)
        error = pointing_error_rad(pose, goal, end)
        if abs(error) > tol_rad:
            raise PoseAssertionError(
                f"assert the {end} points at goal ({goal.x:.3f}, {goal.y:.3f})",
                f"pointing error within {math.degrees(tol_rad):.2f} deg",
                f"{math.degrees(error):+.2f} deg at {source} pose {pose}",
                self.log_path,
            )
        return error

    def _wear(self) -> tuple[float, float]:
        wear = (self.telemetry or {}).get("wear") or {}
        return float(wear.get("wheel_deg", 0.0)), float(wear.get("steer_deg", 0.0))

    def assert_no_motion(
        self,
        duration_sim_s: float,
        tol_m: float = 0.01,
        tol_rad: float = math.radians(0.5),
        tol_wheel_deg: float = 2.0,
    ) -> None:
        """Watch for `duration_sim_s` of sim time from now and fail at once if the rover moves.

        Moving means the truth pose leaves `tol_m` / `tol_rad` of where it was now, or the wheels
        (sum of six, from the encoders) turn more than `tol_wheel_deg`. The window is measured on
        each stream's own clock, so a truth stream that arrives a little behind the telemetry is
        compared sample for sample, not against a stale pose.
        """
        self.settle()  # "now" is the held tick under pace, not whichever stream's message came in first
        with self._cond:
            start_time = self.sim_time_s if self.sim_time_s is not None else 0.0
        end_time = start_time + duration_sim_s
        truth_start = self.wait_until(
            "await the truth at the start of the watch", lambda: self._truth_sample_at(start_time), 30.0
        )
        wheel_start = (
            self.wait_until(
                "await the wheel counter at the start of the watch",
                lambda: self._wheel_sample_at(start_time),
                30.0,
            )
            if self.wheel_trace
            else None
        )
        _, x0, y0, h0 = truth_start
        start_pose = Pose(x0, y0, h0)
        moved: list[str] = []

        def check() -> bool:
            for time_s, x, y, heading in self.truth_trace[-400:]:
                if start_time <= time_s <= end_time:
                    distance = math.hypot(x - x0, y - y0)
                    turn = abs(wrap_angle(heading - h0))
                    if distance > tol_m or turn > tol_rad:
                        moved.append(
                            f"moved {distance:.3f} m and turned {math.degrees(turn):.2f} deg "
                            f"by sim time {time_s}: at {Pose(x, y, heading)}"
                        )
                        return True
            for time_s, wheel_deg in self.wheel_trace[-400:] if wheel_start is not None else ():
                if start_time <= time_s <= end_time and abs(wheel_deg - wheel_start[1]) > tol_wheel_deg:
                    moved.append(
                        f"wheels turned {abs(wheel_deg - wheel_start[1]):.1f} deg by sim time {time_s}"
                    )
                    return True
            truth_done = bool(self.truth_trace) and self.truth_trace[-1][0] >= end_time
            wheels_done = wheel_start is None or self.wheel_trace[-1][0] >= end_time
            return truth_done and wheels_done

        self.wait_until(f"watch for no motion during {duration_sim_s:.1f} s", check, duration_sim_s + 30.0)
        if moved:
            raise MotionAssertionError(
                "assert no motion",
                f"no motion for {duration_sim_s:.1f} s of sim time (tolerance {tol_m} m, "
                f"{math.degrees(tol_rad):.2f} deg, {tol_wheel_deg} wheel deg) from {start_pose}",
                moved[0],
                self.log_path,
            )

    def _truth_sample_at(self, time_s: float) -> tuple[float, float, float, float] | None:
        """The first truth sample at or after `time_s` (sim), if it has arrived."""
        return next((s for s in self.truth_trace[-400:] if s[0] >= time_s), None)

    def _wheel_sample_at(self, time_s: float) -> tuple[float, float] | None:
        """The first wheel-counter sample at or after `time_s` (sim), if it has arrived."""
        later = [s for s in self.wheel_trace[-400:] if s[0] >= time_s]
        return later[0] if later else None

    def synced_poses(self) -> tuple[Pose, Pose]:
        """(truth, estimate) at the same sim time, now: waits until both streams have reached the
        latest sim time seen, so neither is a stale sample from before the rover stopped. Under pace on
        a held clock that is the held tick's, whichever message came first."""
        self.settle()
        with self._cond:
            now = self.sim_time_s if self.sim_time_s is not None else 0.0

        def both() -> tuple[Pose, Pose] | None:
            sample = self._truth_sample_at(now)
            if sample is None or self.telemetry is None or float(self.telemetry.get("time_s", -1.0)) < now:
                return None
            return Pose(sample[1], sample[2], sample[3]), pose_from_telemetry(self.telemetry)

        return self.wait_until("await truth and telemetry at the same sim time", both, 30.0)

    def await_stopped(
        self,
        timeout_sim_s: float = 10.0,
        rate_tol_rad_s: float = STOPPED_RATE_RAD_S,
        tick_tol_deg: float = 0.1,
        since_s: float | None = None,
    ) -> float:
        """Wait until every drive wheel has stopped; return the sim time of the first stopped sample.

        Samples are searched from `since_s` (sim; default now) in the telemetry history, so the
        answer is when the wheels stopped, not when this call happened to look. Stopped: every wheel
        rate in telemetry within `rate_tol_rad_s`, or, where telemetry has no rates, the six-wheel
        encoder counter (`wear.wheel_deg`) moving less than `tick_tol_deg` between two samples.
        """
        if since_s is None:
            self.settle()  # "now" is the held tick under pace (see assert_no_motion)
        with self._cond:
            since = since_s if since_s is not None else (self.sim_time_s or 0.0)

        def stopped() -> float | None:
            first = bisect.bisect_left(self.rate_trace, (since, -math.inf))
            for time_s, max_rate in self.rate_trace[first:]:
                if max_rate <= rate_tol_rad_s:
                    return time_s
            if self.rate_trace:
                return None
            trace = [sample for sample in self.wheel_trace if sample[0] >= since - 0.2]
            for (_, before), (time_s, after) in zip(trace, trace[1:], strict=False):
                if time_s >= since and abs(after - before) <= tick_tol_deg:
                    return time_s
            return None

        return self.wait_until(
            "await every wheel stopped",
            stopped,
            timeout_sim_s,
            seen=lambda: (
                f"drive rates {_drive_rates(self.telemetry or {})}, "
                f"last wheel_deg samples {self.wheel_trace[-3:]}; {self._describe_state()}"
            ),
        )

    # ---- panic and reset -------------------------------------------------------------

    def panic(self, source: str = "test conductor") -> dict[str, Any]:
        """Press the panic stop; assert it latched."""
        answer = self.client.panic(source)
        if answer.get("status") != "latched":
            raise CommandOutcomeError("panic stop", "latched", str(answer), self.log_path)
        return answer

    def restart_clock(self) -> None:
        """Forget the testbed clock and the latest telemetry, truth and traces: the testbed is about to
        begin a new run at tick 0 (an emulator reset), and sim time will go back. Call it once what was
        published before is in (`caught_up`), so nothing of the old run arrives after it. Events stay:
        marks index them."""
        with self._cond:
            self.sim_time_s = None
            self.telemetry = None
            self.truth = None
            self.truth_trace.clear()
            self.rate_trace.clear()
            self.wheel_trace.clear()

    def resync_clock(self) -> None:
        """The testbed clock from the latest telemetry and truth alone, after a `restart_clock`: an event
        of the old run (the gateway's "testbed restarted" fault carries its last time) may have come in
        since, and must not hold the new run's clock up."""
        with self._cond:
            times = [float(m["time_s"]) for m in (self.telemetry, self.truth)
                     if m is not None and isinstance(m.get("time_s"), int | float)]
            self.sim_time_s = max(times) if times else None

    def caught_up(self, last_tick: int) -> bool:
        """The telemetry of `last_tick` and the truth of the tick after it (the held one) are in."""
        with self._cond:
            return self._caught_up(last_tick)

    def reset(self) -> dict[str, Any]:
        """Clear the panic latch and faults (needs authority); assert it was reset."""
        answer = self.client.reset()
        if answer.get("status") != "reset":
            raise CommandOutcomeError("reset", "reset", str(answer), self.log_path)
        return answer

    def publish_verdict(self, verdict: dict[str, Any]) -> None:
        self.client.publish_verdict(verdict)

    # ---- lifecycle -------------------------------------------------------------------

    def close(self) -> None:
        if self._owns_client:
            self.client.close()

    def __enter__(self) -> Conductor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _event_seq_of(reply: dict[str, Any]) -> int | None:
    """The gateway's last published event number in a status or advance reply, if it gives one."""
    seq = reply.get("event_seq")
    return seq if isinstance(seq, int) and not isinstance(seq, bool) else None


def _drive_rates(telemetry: dict[str, Any]) -> list[float]:
    """Wheel rates (rad/s) from telemetry's `drive` entry, whichever of the documented shapes it has."""
    drive = telemetry.get("drive")
    rates: list[float] = []
    if isinstance(drive, dict):
        drive = list(drive.values())
    for entry in drive or []:
        if isinstance(entry, dict):
            value = entry.get("rate_rad_s", entry.get("rate"))
            if isinstance(value, (int, float)):
                rates.append(float(value))
        elif isinstance(entry, (int, float)):
            rates.append(float(entry))
    return rates


def _event_str(event: dict[str, Any]) -> str:
    text = f"{event.get('kind')} {event.get('command') or ''}#{event.get('command_id')}"
    text += f" at {event.get('time_s')}"
    if event.get("reason"):
        text += f": {event['reason']}"
    return text


class TestBuddies:
    """The two test buddies: they carry the umbilical along and hold the panic button.

    They act through the emulator (moving the anchor is the buddies walking) and through the
    gateway's panic key, which anyone may press. They use their own client id.
    """

    __test__ = False  # not a pytest test class

    def __init__(self, client: GroundClient, log_path: str | None = None) -> None:
        self.client = client
        self.log_path = log_path

    def walk_umbilical_to(self, anchor: SitePoint) -> dict[str, Any]:
        """Walk the umbilical's anchor to a site-frame point; assert the emulator did it."""
        answer = self.client.sim_control("move_anchor", x=anchor.x, y=anchor.y)
        if answer.get("status") != "ok":
            step = f"test buddies walk the umbilical anchor to ({anchor.x:.2f}, {anchor.y:.2f})"
            raise CommandOutcomeError(step, "ok", str(answer), self.log_path)
        return answer

    def press_panic(self) -> dict[str, Any]:
        """Press the panic button; assert the gateway latched it."""
        answer = self.client.panic("test buddy")
        if answer.get("status") != "latched":
            raise CommandOutcomeError("test buddy presses panic", "latched", str(answer), self.log_path)
        return answer
