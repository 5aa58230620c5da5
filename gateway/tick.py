"""The gateway's control tick (DESIGN.md "The control tick") and its thread-safe model access.

One loop thread owns the CAN receive side: it records every frame, decodes it, folds status
frames into the current tick's snapshot and, on SYNC(k) (lockstep) or on its own timer
(`clock="realtime"`, for hardware with no SYNC), runs the tick: wait (bounded) for the IMU
packets SYNC announces, build `Sensors`, call `model.tick`, send ESTOP first if latched, then
DRIVE_CMD x6, STEER_CMD x4 with TICK=k, then GATEWAY_HEARTBEAT(TICK=k). Doing the tick on the
receive thread keeps the order CAN gives us (everything before SYNC belongs to tick k) with no
hand-off between threads.

zenoh handlers call `submit`, `panic`, `reset`, `status` from their own threads; one lock
guards the model. `panic` puts ESTOP on the bus from the handler itself, before latching the
model, so the stop does not wait for the next tick.

If no SYNC (lockstep) or no status frame (realtime) arrives for `silence_s` of wall time, the
gateway puts ESTOP and zero setpoints on the bus and latches the model with source "testbed
silent" (the active command faults, the queue is dropped; a reset is needed to go on). Silence is
a state, not an event: while the testbed is silent a reset is refused. When it speaks again the
gateway checks continuity (a SYNC whose tick or sim time went back is a restarted testbed: latched
as "testbed restarted", encoders re-baselined) and refuses a reset until every drive and steer node
has reported since its return. So nothing accepted before a silence can run on a testbed that came
back, and nothing moves until someone resets and commands it.

Paced lockstep (`set_pace(True)`, the authority holder's opt-in): while the model is idle the
gateway HOLDS at SYNC(k) instead of running tick k, and sends GATEWAY_HEARTBEAT(TICK=k, STATE=hold)
every `HOLD_HEARTBEAT_S` so the emulator keeps waiting. Tick k runs only when a ground request
releases it: an accepted command, a reset or a panic releases that one tick (and its reply is
sent after it ran), `advance(n)` releases n ticks. So a sequential conductor's requests land on
repeatable ticks, whatever the wall-clock speed of the machine. With `hold_busy` the gateway holds
while a command runs too, so a conductor can act mid-command (a test buddy's panic, a fault) on a
repeatable tick; it advances the clock itself meanwhile.
"""

from __future__ import annotations

import collections
import contextlib
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import can

from firmware_model.commands import CommandRejected, parse_command
from firmware_model.errors import quote
from firmware_model.geometry import CONTROL_TICK_S, STEERED, WHEELS
from firmware_model.interface import (
    DriveStatus,
    Event,
    ImuSample,
    Obstacle,
    Sensors,
    Setpoints,
    SteerStatus,
    UmbilicalStatus,
    VoFix,
)
from gateway.errors import GatewayInputError
from logs.recorder import Recorder, encode_json
from logs.schemas import mavlink_raw
from wire.codec import (
    COUNTER_MODULO,
    DRIVE_CMD,
    DRIVE_RATE_LIMIT_RAD_S,
    ESTOP_RESET_SOURCE,
    ESTOP_SOURCE,
    FAULT_BIT,
    GATEWAY_STATE,
    IMU_COUNT_MODULO,
    STEER_ANGLE_LIMIT_RAD,
    STEER_CMD,
    TICK_MODULO,
    AngleUnwrapper,
    Codec,
    Decoded,
    EncodeError,
    fault_names,
)
from wire.transport import send_frames

TESTBED_SILENT = "testbed silent"
TESTBED_RESTARTED = "testbed restarted"
PACE_HOLDER_LOST = "pace holder lost authority"
"""Why a command held mid-motion (hold_busy) is stopped when its holder's authority ends: nobody is
there to watch it drive on, so it does not resume on its own."""
MODEL_TICK_FAILED = "model tick failed"
DEFAULT_SILENCE_S = 1.0
"""Wall-clock bound on testbed silence before the gateway stops all motion."""
DEFAULT_IMU_WAIT_S = 1.0
"""Wall-clock bound on waiting for the IMU packet(s) a SYNC announces. The emulator sent them on
loopback before SYNC, so they are late (a loaded machine), not lost: a long bound keeps a packet in
its own tick; the gateway sends hold heartbeats meanwhile so the emulator keeps waiting."""
HOLD_HEARTBEAT_S = 0.1
"""Wall interval of GATEWAY_HEARTBEAT(STATE=hold) while the gateway holds a tick (emulator timeout 0.5 s)."""
HOLD_WAIT_S = 0.01
"""While a tick is held the loop waits on the release (a ground request notifies it at once) at most
this long (wall) between looks at the bus: in lockstep the emulator sends nothing while it waits for us,
and what does come stays in the socket buffer meanwhile."""
RELEASE_WAIT_S = 3.0
"""Wall bound on a ground request waiting for the next tick it released (a dead testbed never runs
it); under the clients' 5 s query timeout."""

ESTOP_SOURCE_PANIC = ESTOP_SOURCE["panic_request"]
"""ESTOP.SOURCE when a panic request put it on the bus from the zenoh handler."""
ESTOP_SOURCE_LATCHED = ESTOP_SOURCE["latched"]
"""ESTOP.SOURCE when the tick repeats it while the model's latch is set."""
ESTOP_SOURCE_SILENCE = ESTOP_SOURCE["testbed_silent"]
"""ESTOP.SOURCE when the gateway stops everything because the testbed went silent or restarted."""
ESTOP_RESET_SOURCE_REQUEST = ESTOP_RESET_SOURCE["reset_request"]

HEARTBEAT_IDLE = GATEWAY_STATE["idle"]
HEARTBEAT_DRIVING = GATEWAY_STATE["driving"]
HEARTBEAT_FAULTED = GATEWAY_STATE["faulted"]
HEARTBEAT_ESTOP = GATEWAY_STATE["estop"]
HEARTBEAT_HOLD = GATEWAY_STATE["hold"]
"""GATEWAY_HEARTBEAT.STATE "hold" is not the end of the tick: "alive, keep waiting for tick k"."""

_DRIVE_STATUS_NAMES = {f"DRIVE_STATUS_{w}": i for i, w in enumerate(WHEELS)}
_STEER_STATUS_NAMES = {f"STEER_STATUS_{c}": i for i, c in enumerate(STEERED)}
_MOTION_NODES = tuple(f"DRIVE_{w}" for w in WHEELS) + tuple(f"STEER_{c}" for c in STEERED)
"""Nodes that must all have reported after a silence or restart before a reset is allowed."""


class Model(Protocol):
    """The part of firmware_model.MobilityModel the gateway uses (DESIGN.md "The model")."""

    def submit(self, command: Any) -> Any: ...
    def tick(self, sensors: Sensors) -> tuple[Setpoints, list[Event]]: ...
    def panic(self, source: str) -> list[Event]: ...
    def abort(self, reason: str, detail: dict | None = None, estop: bool = False) -> list[Event]: ...
    def reset(self) -> list[Event]: ...
    def telemetry(self) -> dict: ...


class Publisher(Protocol):
    """Where events and telemetry go (gateway.ground.GroundServer on zenoh)."""

    def publish_event(self, event: dict[str, Any]) -> None: ...
    def publish_telemetry(self, telemetry: dict[str, Any], payload: bytes) -> None:
        """`payload` is `telemetry` as JSON (logs.recorder.encode_json), encoded once per tick for
        zenoh and the MCAP alike."""
        ...


@dataclass
class GatewayConfig:
    """Tick behaviour; every time here is wall-clock seconds except `tick_s` (testbed s)."""

    clock: str = "lockstep"
    """'lockstep': tick on SYNC; 'realtime': tick every tick_s of wall time (hardware, no SYNC)."""
    tick_s: float = CONTROL_TICK_S
    silence_s: float = DEFAULT_SILENCE_S
    imu_wait_s: float = DEFAULT_IMU_WAIT_S
    pace: bool = False
    """Start paced (lockstep): hold from the first SYNC, with no holder, until the authority holder
    releases ticks or turns pace off; so the ticks before the first command do not depend on the
    wall-clock speed of the machine."""
    record_decoded: bool = False
    """Also write /can/decoded (JSON per frame, `vstb gateway --record-decoded`); raw /can/rx and /can/tx
    are always written. Off by default since log format 2: serialising every frame a second time was
    the gateway's largest cost per tick (docs/benchmarks.md, "Per-tick CPU budget"), and `vstb review`
    decodes the raw frames with the same DBC."""

    def __post_init__(self) -> None:
        if self.clock not in ("lockstep", "realtime"):
            raise GatewayInputError(f"clock must be 'lockstep' or 'realtime', got {self.clock!r}")
        for name in ("tick_s", "silence_s", "imu_wait_s"):
            if not getattr(self, name) > 0:
                raise GatewayInputError(f"{name} must be > 0 s, got {getattr(self, name)}")


@dataclass
class GatewayStats:
    """Counters of the tick loop (exposed in vstb/status under "gateway")."""

    frames_rx: int = 0
    frames_tx: int = 0
    ticks: int = 0
    syncs: int = 0
    imu_samples: int = 0
    vo_fixes: int = 0
    imu_late: int = 0
    """Ticks whose announced IMU packet(s) did not arrive within imu_wait_s."""
    imu_slow: int = 0
    """Ticks whose IMU packet(s) came in, but only after HOLD_HEARTBEAT_S of waiting."""
    held_ticks: int = 0
    """Lockstep ticks held (pace on, model idle) until a ground request released them."""
    hold_heartbeats: int = 0
    silences: int = 0
    restarts: int = 0
    """SYNCs whose tick or sim time went back: the testbed restarted under the gateway."""
    estops_sent: int = 0
    send_errors: int = 0
    recv_errors: int = 0
    frame_errors: int = 0
    """Frames whose handling raised (a decoded value of the wrong type, say): counted and dropped."""
    clamped: int = 0
    """Setpoints outside the DBC range, clamped (a model bug if ever non-zero)."""
    tick_errors: int = 0
    tick_latency_s: collections.deque = field(default_factory=lambda: collections.deque(maxlen=4096))
    """Wall time from SYNC receipt to GATEWAY_HEARTBEAT sent, the last 4096 ticks (s)."""

    def as_dict(self) -> dict[str, Any]:
        out = {k: v for k, v in self.__dict__.items() if k != "tick_latency_s"}
        lat = sorted(self.tick_latency_s)
        if lat:
            out["tick_latency_p50_ms"] = round(lat[len(lat) // 2] * 1e3, 3)
            out["tick_latency_p99_ms"] = round(lat[min(len(lat) - 1, int(len(lat) * 0.99))] * 1e3, 3)
        return out


def _measured(status: DriveStatus | SteerStatus | None) -> dict[str, Any]:
    """A status frame's readings for telemetry (rad, rad/s, A, FAULT bits); None values when silent."""
    if status is None:
        return {"angle_rad": None, "rate_rad_s": None, "current_a": None, "fault": None}
    return {"angle_rad": status.angle_rad, "rate_rad_s": status.rate_rad_s, "current_a": status.current_a,
            "fault": sum(FAULT_BIT[name] for name in status.faults)}


def _event_dict(event: Event) -> dict[str, Any]:
    return {"kind": event.kind, "time_s": event.time_s, "command_id": event.command_id,
            "command": event.command, "reason": event.reason, "detail": dict(event.detail)}


class _TickInputs:
    """What arrived since the previous tick: the latest status per node, hazards, umbilical."""

    def __init__(self) -> None:
        self.drive: list[DriveStatus | None] = [None] * len(WHEELS)
        self.steer: list[SteerStatus | None] = [None] * len(STEERED)
        self.umbilical: UmbilicalStatus | None = None
        self.hazards: list[Obstacle] = []
        self.status_frames = 0


class Gateway:
    """The control tick between a CAN bus, an IMU receiver, the mobility model and the ground.

    `start()` runs the loop thread; `stop()` ends it, sends stop setpoints and returns.
    The recorder and publisher are optional so the tick can run bare in a benchmark.
    """

    def __init__(self, bus: can.BusABC, imu: Any, model: Model, *, recorder: Recorder | None = None,
                 publisher: Publisher | None = None, config: GatewayConfig | None = None,
                 codec: Codec | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.imu = imu
        self.model = model
        self.recorder = recorder
        self.publisher = publisher
        self.mavlink_forward: Callable[[bytes], None] | None = None
        """Called with each accepted MAVLink frame of the IMU link (vstb gateway --mavlink-forward)."""
        self.config = config or GatewayConfig()
        self.codec = codec or Codec()
        self.stats = GatewayStats()
        self._clock = clock
        self._model_lock = threading.RLock()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._unwrap = AngleUnwrapper()
        self._inputs = _TickInputs()
        self._imu_pending: list[ImuSample] = []
        self._vo_pending: list[VoFix] = []
        self._imu_shortfall = 0
        self._tick = -1
        self._tick_high = 0
        self._time_s = 0.0
        self._estop_counter = 0
        self._heartbeat_counter = 0
        self._last_sync_wall: float | None = None
        self._last_status_wall: float | None = None
        self._silenced_after: float | None = None
        self._testbed = "up"
        """'up'; 'silent' (no SYNC/status for silence_s: reset refused); 'back' (spoke again after a
        silence or restart: reset refused until every motion node reported, see `_reset_refusal`)."""
        self._heard_since_back: set[str] = set()
        self._restarted = False
        """The next tick's Sensors carry testbed_restarted (the estimate re-baselines)."""
        self._last_sync: tuple[int, float] | None = None
        """Realtime: the previous SYNC's (TICK, sim time s), to see the testbed's clock go back."""
        self._last_telemetry: dict[str, Any] = {}
        self._start_wall = clock()
        self._id = {name: self.codec.frame_id(name) for name in ("SYNC", "ESTOP", "HAZARD")}
        self._pace = self.config.pace and self.config.clock == "lockstep"
        self._pace_valid: Callable[[], bool] | None = None
        self._hold_busy = False
        """Under pace, hold also while a command runs (see the module docstring)."""
        self._held: tuple[int, float] | None = None
        """(tick, time_s) of the SYNC the gateway holds, or None."""
        self._run_until = -1
        """Held ticks up to this one are released (pace)."""
        self._done_tick = -1
        """The last tick whose tick work (frames, events, telemetry) is complete."""
        self._ticks_done = 0
        """Ticks whose work is complete since the gateway started: never reset, unlike `_done_tick`,
        which a testbed restart sets back, so a wait for released ticks is not fooled by one."""
        self._was_held = False
        self._last_hold_heartbeat = 0.0
        self._ticked = threading.Condition(self._model_lock)
        self._event_seq = 0
        """The `seq` of the last event published: every event carries its number, and status and
        advance replies the latest, so a pacing conductor knows which events it has yet to hear."""
        self._emit_lock = threading.Lock()
        """Events are numbered and published in one order (the tick thread and ground requests emit)."""

    # ---- lifecycle ------------------------------------------------------------------------------

    def start(self) -> None:
        """Start the loop thread (idempotent)."""
        if self._thread is None:
            self._start_wall = self._clock()
            self._thread = threading.Thread(target=self._run, name="gateway-tick", daemon=True)
            self._thread.start()

    def stop(self, send_stop: bool = True) -> None:
        """End the loop; with `send_stop`, command every drive to 0 and disabled on the way out."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if send_stop:
            self._send_setpoints(Setpoints(), self._tick)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ---- ground-side entry points (zenoh threads) ----------------------------------------------------

    def submit(self, client: str, command: Any, args: Any) -> dict[str, Any]:
        """Validate and hand a command to the model; the reply is immediate (never waits for a tick)."""
        if args is None:
            args = {}
        try:
            parsed = parse_command(command, args)
        except CommandRejected as exc:
            reply = {"status": "rejected", "reason": exc.reason}
        else:
            with self._model_lock:
                ack = self.model.submit(parsed)
                ticks_done = self._release(1) if ack.accepted else None
            if ack.accepted:
                reply = {"status": "accepted", "command_id": ack.command_id}
            else:
                reply = {"status": "rejected", "reason": ack.reason}
            if ticks_done is not None:
                self._await_tick(ticks_done)
        self.record_command_request(client, command, args, reply)
        return reply

    def panic(self, client: str, source: str) -> dict[str, Any]:
        """ESTOP on the bus now, from this thread; then latch the model and tell everyone, and only then
        release the held tick (under pace): as with a reset, the panic is heard before that tick."""
        self._send_estop(ESTOP_SOURCE_PANIC)
        with self._model_lock:
            events = self.model.panic(source or client)
            latched_s = self._time_s
        self._emit(events)
        with self._model_lock:
            ticks_done = self._release(1)
        if ticks_done is not None:
            self._await_tick(ticks_done)
        return {"status": "latched", "time_s": latched_s}

    def reset(self, client: str) -> dict[str, Any]:
        """Clear the model's latch and faults, and ESTOP_RESET every controller; refused while the
        testbed is silent, or back from a silence or restart with a motion node not yet heard."""
        with self._model_lock:
            refusal = self._reset_refusal()
            if refusal:
                return {"status": "rejected", "reason": refusal}
            self._testbed = "up"
            events = self.model.reset()
        # ESTOP_RESET goes on the bus before the tick it releases: the controllers clear their latch
        # in that tick under pace, every time, not in the next one when the tick loop is quicker
        self._send([self._encode("ESTOP_RESET", {"SOURCE": ESTOP_RESET_SOURCE_REQUEST,
                                                  "COUNTER": self._next_estop_counter()})])
        # the reset's events before the tick they precede: released first, that tick's truth could be
        # logged (and heard) before the reset that began its run
        self._emit(events)
        with self._model_lock:
            ticks_done = self._release(1)
        if ticks_done is not None:
            self._await_tick(ticks_done)
        return {"status": "reset"}

    def _reset_refusal(self) -> str:
        """Why the testbed's state refuses a reset now ('' when it does not; model lock held)."""
        if self._testbed == "silent":
            what = "SYNC" if self.config.clock == "lockstep" else "status frame"
            return f"{TESTBED_SILENT}: no {what} from the testbed; reset refused until it speaks again"
        if self._testbed == "back":
            missing = [n for n in _MOTION_NODES if n not in self._heard_since_back]
            if missing:
                return (f"testbed back but incomplete: no status yet from {', '.join(missing)}; "
                        "reset refused until every drive and steer node reports")
        return ""

    @property
    def testbed_state(self) -> str:
        """'up', 'silent' or 'back' (see the module docstring)."""
        return self._testbed

    def advance(self, ticks: int) -> dict[str, Any]:
        """Run `ticks` more lockstep ticks (released from the hold under pace); reply after they ran."""
        if isinstance(ticks, bool) or not isinstance(ticks, int) or not 1 <= ticks <= 10_000:
            raise GatewayInputError(f"'ticks' must be an integer from 1 to 10000, got {quote(ticks)}")
        if self.config.clock != "lockstep":
            return {"status": "rejected", "reason": "advance needs the lockstep clock"}
        with self._model_lock:
            target = self._next_tick() + ticks - 1
            self._run_until = max(self._run_until, target)
            ticks_done = self._ticks_done_at(target)
            self._ticked.notify_all()  # wake the loop if it waits on a held tick
        if not self._await_tick(ticks_done):
            why = f"tick {target} not reached: no tick ran for {RELEASE_WAIT_S:.0f} s (wall)"
            return {"status": "rejected", "reason": why, "tick": self._done_tick}
        held = self._await_next_sync(target)
        return {"status": "ok", "tick": self._done_tick, "time_s": self._time_s, "held": held,
                "event_seq": self._event_seq}

    def _await_next_sync(self, tick: int) -> bool:
        """After `tick` ran: wait (briefly, wall) for the next SYNC; True if the gateway now holds it,
        so a pacing client knows at once that it may advance again."""
        deadline = self._clock() + HOLD_HEARTBEAT_S * 5
        with self._ticked:
            while self._held is None and self._done_tick <= tick and not self._stop.is_set():
                remaining = deadline - self._clock()
                if remaining <= 0:
                    break
                self._ticked.wait(min(remaining, 0.05))
            return self._held is not None

    def set_pace(self, on: bool, still_valid: Callable[[], bool] | None = None,
                 hold_busy: bool = False) -> bool:
        """Turn pace on or off (`hold_busy`: hold while a command runs too); `still_valid()` False
        (authority lost) turns it off. Lockstep only."""
        with self._model_lock:
            self._pace = bool(on) and self.config.clock == "lockstep"
            self._pace_valid = still_valid if self._pace else None
            self._hold_busy = bool(hold_busy) and self._pace
            self._ticked.notify_all()  # pace off releases a held tick
            return self._pace

    @property
    def pace(self) -> bool:
        return self._pace

    def _next_tick(self) -> int:
        """The tick a request now lands on: the held one, else the one after the last tick run."""
        return self._held[0] if self._held is not None else self._tick + 1

    def _release(self, ticks: int) -> int | None:
        """Under pace (model lock held): release `ticks` ticks from now; the `_ticks_done` count to wait
        for (`_await_tick`)."""
        if not self._pace:
            return None
        target = self._next_tick() + ticks - 1
        self._run_until = max(self._run_until, target)
        self._ticked.notify_all()  # wake the loop if it waits on a held tick
        return self._ticks_done_at(target)

    def _ticks_done_at(self, tick: int) -> int:
        """(Model lock held) what `_ticks_done` will be once `tick` has run."""
        return self._ticks_done + max(0, tick - self._done_tick)

    def _await_tick(self, ticks_done: int) -> bool:
        """Wait (bounded, wall) until `_ticks_done` reaches `ticks_done` (a `_release`); False if it did
        not. Counted, not compared with tick numbers: a released tick that ran, and then a testbed
        restart that set the tick numbers back (the reset's own release), is still a tick that ran."""
        deadline = self._clock() + RELEASE_WAIT_S
        with self._ticked:
            seen = self._ticks_done
            while self._ticks_done < ticks_done:
                if self._ticks_done != seen:  # ticks are running: the bound is on a stall, not the total
                    seen, deadline = self._ticks_done, self._clock() + RELEASE_WAIT_S
                remaining = deadline - self._clock()
                if remaining <= 0 or self._stop.is_set():
                    return False
                self._ticked.wait(min(remaining, 0.1))
        return True

    def status(self) -> dict[str, Any]:
        """The latest tick's telemetry with the model's state as it is now (a panic or a silence latched
        since that tick shows at once), plus gateway counters."""
        with self._model_lock:
            telemetry = dict(self._last_telemetry)
            telemetry.update(self._telemetry())
        telemetry.setdefault("tick", self._tick)
        telemetry["held"] = self._held is not None
        telemetry["pace"] = self._pace
        telemetry["hold_busy"] = self._hold_busy
        telemetry["testbed"] = self._testbed
        telemetry["event_seq"] = self._event_seq
        telemetry["gateway"] = self.stats.as_dict()
        imu_stats = getattr(self.imu, "stats", None)
        if imu_stats is not None:
            telemetry["gateway"]["imu_link"] = imu_stats.as_dict()
        if self.recorder is not None:
            telemetry["gateway"]["recorder_dropped"] = self.recorder.stats.dropped
        return telemetry

    def record_command_request(self, client: str | None, command: Any, args: Any,
                               reply: dict[str, Any]) -> None:
        if self.recorder is not None:
            self.recorder.record("/commands", {"kind": "request", "time_s": self._time_s, "client": client,
                                               "command": command, "args": args, "reply": reply,
                                               "command_id": reply.get("command_id"),
                                               "reason": reply.get("reason", "")})

    def record_external(self, topic: str, obj: dict[str, Any]) -> None:
        """Log a verdict ('/verdicts') or emulator truth ('truth'); truth never reaches the model."""
        if self.recorder is None:
            return
        if topic == "truth":
            self.recorder.record("/truth", obj)
            # a malformed truth sample keeps only the raw /truth record above
            with contextlib.suppress(KeyError, TypeError, ValueError):
                self.recorder.record_pose(
                    "truth", float(obj["x"]), float(obj["y"]), float(obj["heading"]),
                    time_s=obj.get("time_s"), z_m=float(obj.get("z", 0.0)),
                    roll_rad=float(obj.get("roll", 0.0)), pitch_rad=float(obj.get("pitch", 0.0)))
        else:
            self.recorder.record(topic, obj)
            if topic == "/verdicts":  # a test ended: whoever reads its log reads it now
                self.recorder.flush_soon()

    # ---- the loop -------------------------------------------------------------------------------

    def _run(self) -> None:
        realtime = self.config.clock == "realtime"
        next_tick = self._clock() + self.config.tick_s
        while not self._stop.is_set():
            timeout = max(0.0, next_tick - self._clock()) if realtime else 0.05
            if self._held is not None:  # a held tick: wait for its release, then look at the bus
                self._wait_release(HOLD_WAIT_S)
                timeout = 0.0
            try:
                msg = self.bus.recv(timeout=min(timeout, 0.05))
            except (can.CanError, OSError):  # a bad datagram or a bus hiccup: count it, keep ticking
                self.stats.recv_errors += 1
                msg = None
            if msg is not None:
                try:
                    self._on_frame(msg)
                except Exception:  # one bad frame must not stop the tick loop: count and drop it
                    self.stats.frame_errors += 1
            now = self._clock()
            if self._held is not None:
                self._serve_hold(now)
                continue
            if realtime and now >= next_tick:
                next_tick += self.config.tick_s
                if next_tick < now:  # fell behind (machine paused): do not burst
                    next_tick = now + self.config.tick_s
                self._realtime_tick(now)
            self._watch_silence(now)

    def _on_frame(self, msg: can.Message) -> None:
        t_ns = time.time_ns()
        self.stats.frames_rx += 1
        recorder = self.recorder
        if recorder is not None:
            recorder.record_can("rx", msg.arbitration_id, bytes(msg.data), log_time_ns=t_ns,
                                flags=(1 if msg.is_extended_id else 0) | (2 if msg.is_remote_frame else 0)
                                | (4 if msg.is_error_frame else 0))
        decoded = self.codec.decode(msg)
        if decoded is None:
            return
        if recorder is not None and self.config.record_decoded:
            recorder.record("/can/decoded", {"dir": "rx", "name": decoded.name, "id": decoded.frame_id,
                                             "signals": decoded.signals}, log_time_ns=t_ns)
        self._fold(decoded)
        if decoded.frame_id == self._id["SYNC"]:
            self.stats.syncs += 1
            self._last_sync_wall = self._clock()
            if self.config.clock == "lockstep":
                self._check_continuity(decoded)
                self._lockstep_tick(decoded)
            else:
                self._check_realtime_continuity(decoded)
        elif self.config.clock == "realtime" and self._testbed == "silent" and self._inputs.status_frames:
            self._testbed_back(restarted=False)

    def _fold(self, d: Decoded) -> None:
        """Fold one status frame into the current tick's inputs."""
        s = d.signals
        inputs = self._inputs
        index = _DRIVE_STATUS_NAMES.get(d.name)
        if index is not None:
            wheel = WHEELS[index]
            self._heard_since_back.add(f"DRIVE_{wheel}")
            inputs.drive[index] = DriveStatus(angle_rad=self._unwrap.unwrap(wheel, float(s["ANGLE"])),
                                              rate_rad_s=float(s["RATE"]), current_a=float(s["CURRENT"]),
                                              faults=fault_names(int(s["FAULT"])))
            inputs.status_frames += 1
            self._last_status_wall = self._clock()
            return
        index = _STEER_STATUS_NAMES.get(d.name)
        if index is not None:
            self._heard_since_back.add(f"STEER_{STEERED[index]}")
            inputs.steer[index] = SteerStatus(angle_rad=float(s["ANGLE"]), current_a=float(s["CURRENT"]),
                                              faults=fault_names(int(s["FAULT"])),
                                              rate_rad_s=float(s["RATE"]))
            inputs.status_frames += 1
            self._last_status_wall = self._clock()
            return
        if d.name == "UMBILICAL_STATUS":
            inputs.umbilical = UmbilicalStatus(paid_out_m=float(s["PAID_OUT"]), length_m=float(s["LENGTH"]),
                                               tension_n=float(s["TENSION"]), taut=bool(s["TAUT"]))
        elif d.name == "HAZARD" and int(s["COUNT"]) > 0:
            inputs.hazards.append(Obstacle(x_m=float(s["X"]), y_m=float(s["Y"]), radius_m=float(s["RADIUS"])))

    # ---- IMU ----------------------------------------------------------------------------------

    def _poll_imu(self) -> None:
        if self.imu is None:
            return
        items = self.imu.poll()
        if self.recorder is not None or self.mavlink_forward is not None:  # raw frames for MAVLink tools
            wall_ns = time.time_ns()
            for frame in self.imu.take_raw():
                if self.recorder is not None:  # vstb review --export-tlog
                    self.recorder.record("/mavlink/raw", mavlink_raw(frame, self._time_s, wall_ns),
                                         log_time_ns=wall_ns)
                if self.mavlink_forward is not None:  # a ground station watching live
                    self.mavlink_forward(frame)
        for item in items:
            if isinstance(item, ImuSample):
                self._imu_pending.append(item)
                self.stats.imu_samples += 1
                if self.recorder is not None:
                    self.recorder.record("/imu", item)
            elif isinstance(item, VoFix):
                self._vo_pending.append(item)
                self.stats.vo_fixes += 1
                if self.recorder is not None:
                    self.recorder.record("/vo", item)

    def _imu_behind(self, announced: int) -> int:
        """How many announced IMU packets have not arrived yet (0 when caught up or ahead)."""
        received = (self.stats.imu_samples + self._imu_shortfall) % IMU_COUNT_MODULO
        behind = (announced - received) % IMU_COUNT_MODULO
        if behind >= IMU_COUNT_MODULO // 2:  # ahead: late packets arrived after an earlier timeout
            ahead = IMU_COUNT_MODULO - behind
            self._imu_shortfall -= min(self._imu_shortfall, ahead)
            return 0
        return behind

    def _wait_imu(self, announced: int, tick: int | None = None) -> None:
        """Wait (bounded by imu_wait_s) until the IMU packets SYNC announces are in."""
        self._poll_imu()
        if self.imu is None:
            return
        start = self._clock()
        deadline = start + self.config.imu_wait_s
        next_hold = start + HOLD_HEARTBEAT_S
        slow = False
        while (behind := self._imu_behind(announced)) > 0:
            now = self._clock()
            if now >= deadline:
                self.stats.imu_late += 1
                self._imu_shortfall += behind
                return
            if tick is not None and now >= next_hold:  # a long wait: tell the emulator to keep waiting
                self._send_hold_heartbeat(tick)
                next_hold = now + HOLD_HEARTBEAT_S
                slow = True
            time.sleep(0.0005)
            self._poll_imu()
        if slow:
            self.stats.imu_slow += 1

    # ---- ticks --------------------------------------------------------------------------------

    def _check_continuity(self, sync: Decoded) -> None:
        """A SYNC after a silence ends it; one whose tick or sim time went back is a restarted testbed."""
        low = int(sync.signals["TICK"])
        time_s = float(sync.signals["SIM_TIME_MS"]) / 1000.0
        went_back = self._tick >= 0 and (time_s < self._time_s or (
            low <= self._tick % TICK_MODULO and low >= (self._tick % TICK_MODULO) - TICK_MODULO // 2))
        if went_back:
            self._poll_imu()
            # the IMU count starts again too: count what has arrived as caught up with this SYNC
            self._imu_shortfall = (int(sync.signals["IMU_COUNT"]) - self.stats.imu_samples) % IMU_COUNT_MODULO
            self._testbed_back(restarted=True, detail={"tick": low, "time_s": time_s,
                                                       "last_tick": self._tick, "last_time_s": self._time_s})
        elif self._testbed == "silent":
            self._testbed_back(restarted=False)

    def _check_realtime_continuity(self, sync: Decoded) -> None:
        """Realtime: the gateway ticks on its own clock, but a SYNC whose tick or sim time went back from
        the previous SYNC's is still a restarted testbed (an emulator reset or a new process): its
        encoders start again at zero, and the command it was driving must not go on."""
        low = int(sync.signals["TICK"])
        time_s = float(sync.signals["SIM_TIME_MS"]) / 1000.0
        last, self._last_sync = self._last_sync, (low, time_s)
        if last is not None and (time_s < last[1] or last[0] - TICK_MODULO // 2 <= low < last[0]):
            self._testbed_back(restarted=True, detail={"tick": low, "time_s": time_s,
                                                       "last_tick": last[0], "last_time_s": last[1]})

    def _testbed_back(self, restarted: bool, detail: dict[str, Any] | None = None) -> None:
        """The testbed speaks again: refuse resets until every motion node reported; after a restart,
        start the encoder series (and, in lockstep, the tick count) again and latch the stop."""
        if restarted:
            self._send_estop(ESTOP_SOURCE_SILENCE)
        with self._model_lock:
            self._testbed = "back"
            self._heard_since_back = set()
            if not restarted:
                return
            self.stats.restarts += 1
            if self.config.clock == "lockstep":  # realtime ticks count the gateway's own clock
                self._tick, self._tick_high, self._run_until, self._done_tick = -1, 0, -1, -1
            self._unwrap.reset()
            self._inputs.drive = [None] * len(WHEELS)  # unwrapped against the old series: not trusted
            self._restarted = True
            events = self.model.abort(TESTBED_RESTARTED, detail or {}, estop=True)
        self._emit(events)

    def _lockstep_tick(self, sync: Decoded) -> None:
        received_wall = self._clock()
        low = int(sync.signals["TICK"])
        if self._tick >= 0 and low < (self._tick % TICK_MODULO) - TICK_MODULO // 2:
            self._tick_high += TICK_MODULO
        tick = self._tick_high + low
        self._wait_imu(int(sync.signals["IMU_COUNT"]), tick)
        time_s = float(sync.signals["SIM_TIME_MS"]) / 1000.0
        with self._model_lock:
            hold = self._pace and tick > self._run_until and (self._hold_busy or self._model_idle())
            if hold:
                self._held = (tick, time_s)
                self._ticked.notify_all()
        if hold:
            self.stats.held_ticks += 1
            self._send_hold_heartbeat(tick)
            return
        self._run_tick(tick, time_s, received_wall)

    def _latch_model_failure(self, time_s: float, exc: Exception) -> list[Event]:
        """A tick the model raised in: ESTOP on the bus, and the model aborted with the stop latched, so
        the command it was running never resumes on a later tick that does not raise."""
        self._send_estop(ESTOP_SOURCE_LATCHED)
        reason = f"{MODEL_TICK_FAILED}: {exc!r}"
        try:
            with self._model_lock:
                return self.model.abort(reason, {}, estop=True)
        except Exception:  # the model cannot even abort: the ESTOP on the bus holds the rover
            return [Event("faulted", time_s, reason=reason)]

    def _model_idle(self) -> bool:
        """No active command and an empty queue (model lock held)."""
        telemetry = self.model.telemetry()
        return not telemetry.get("active") and not telemetry.get("queue")

    def _serve_hold(self, now: float) -> None:
        """While a tick is held: run it once released (or pace ended), else keep the emulator waiting."""
        assert self._held is not None
        tick, time_s = self._held
        valid = self._pace_valid
        if self._pace and valid is not None and not valid():
            self._end_pace_of_lost_holder()
        with self._model_lock:
            release = (not self._pace or tick <= self._run_until
                       or (not self._hold_busy and not self._model_idle()))
            if release:
                self._held = None
        if release:
            self._last_sync_wall = now  # the testbed waited for us: its silence starts now
            self._was_held = True
            self._run_tick(tick, time_s, now)
        elif now - self._last_hold_heartbeat >= HOLD_HEARTBEAT_S:
            self._send_hold_heartbeat(tick)

    def _end_pace_of_lost_holder(self) -> None:
        """The pace holder's authority ended (expired, or taken over): pace ends. A command it held
        mid-motion (hold_busy) is stopped first, with a latched fault, so the held tick that now runs
        sends zeros: it was paused by someone who is no longer there."""
        with self._model_lock:
            busy = self._hold_busy and not self._model_idle()
            events = self.model.abort(PACE_HOLDER_LOST, {}) if busy else []
        self._emit(events)  # heard before the released tick's telemetry, as with a panic
        self.set_pace(False)

    def _wait_release(self, timeout_s: float) -> None:
        """While the held tick is still held, wait (at most `timeout_s` wall) for a ground request to
        release it; `_release`, `advance` and `set_pace` notify, so the tick runs at once."""
        with self._ticked:
            held = self._held
            if held is not None and self._pace and held[0] > self._run_until and self._model_idle():
                self._ticked.wait(timeout_s)

    def _send_hold_heartbeat(self, tick: int) -> None:
        """GATEWAY_HEARTBEAT(TICK=tick, STATE=hold): alive, tick not done yet, keep waiting."""
        self._last_hold_heartbeat = self._clock()
        self._heartbeat_counter = (self._heartbeat_counter + 1) % COUNTER_MODULO
        self._send([self._encode("GATEWAY_HEARTBEAT", {"TICK": max(0, tick) % TICK_MODULO,
                                                       "STATE": HEARTBEAT_HOLD,
                                                       "COUNTER": self._heartbeat_counter})])
        self.stats.hold_heartbeats += 1

    def _realtime_tick(self, now: float) -> None:
        self._poll_imu()
        self._run_tick(self._tick + 1, now - self._start_wall, now)

    def _run_tick(self, tick: int, time_s: float, started_wall: float) -> None:
        inputs, self._inputs = self._inputs, _TickInputs()
        sensors = Sensors(time_s=time_s, tick=tick, drive=tuple(inputs.drive), steer=tuple(inputs.steer),
                          imu=tuple(self._imu_pending), umbilical=inputs.umbilical,
                          hazards=tuple(inputs.hazards), vo_fixes=tuple(self._vo_pending),
                          testbed_restarted=self._restarted)
        self._restarted = False
        self._imu_pending, self._vo_pending = [], []
        was_held, self._was_held = self._was_held, False
        try:
            with self._model_lock:
                self._tick, self._time_s = tick, time_s
                setpoints, events = self.model.tick(sensors)
                telemetry = self._telemetry()
        except Exception as exc:  # a model bug must not take the bus down: stop, latch, and say why
            self.stats.tick_errors += 1
            setpoints, events = Setpoints(), self._latch_model_failure(time_s, exc)
            telemetry = dict(self._last_telemetry)
        self._send_setpoints(setpoints, tick, heartbeat_state=self._heartbeat_state(telemetry, setpoints))
        self.stats.ticks += 1
        self.stats.tick_latency_s.append(self._clock() - started_wall)
        self._emit(events)
        telemetry.setdefault("time_s", time_s)
        telemetry["tick"] = tick
        telemetry["pace"] = self._pace
        telemetry["held"] = was_held
        self._add_actuators(telemetry, sensors, setpoints)
        self._last_telemetry = telemetry
        payload = encode_json(telemetry) if self.publisher is not None or self.recorder is not None else b""
        if self.publisher is not None:
            self.publisher.publish_telemetry(telemetry, payload)
        if self.recorder is not None:
            self.recorder.record_encoded("/telemetry", payload)
            pose = telemetry.get("pose") or {}
            if all(isinstance(pose.get(k), int | float) for k in ("x", "y", "heading")):
                self.recorder.record_pose("estimate", pose["x"], pose["y"], pose["heading"], time_s=time_s)
        with self._ticked:
            self._done_tick = tick
            self._ticks_done += 1
            self._ticked.notify_all()

    @staticmethod
    def _add_actuators(telemetry: dict[str, Any], sensors: Sensors, sp: Setpoints) -> None:
        """Actuator states (this tick's status frames and the setpoints just sent) and the umbilical,
        unless the model already reports them: lists in WHEELS / STEERED order, None fields when silent."""
        if "drive" not in telemetry:
            telemetry["drive"] = [
                {"name": wheel, **_measured(d), "rate_cmd_rad_s": float(sp.drive_rate_rad_s[i]),
                 "enable": bool(sp.drive_enable[i])}
                for i, (wheel, d) in enumerate(zip(WHEELS, sensors.drive, strict=True))]
        if "steer" not in telemetry:
            telemetry["steer"] = [
                {"name": corner, **_measured(d), "angle_cmd_rad": float(sp.steer_angle_rad[i]),
                 "enable": bool(sp.steer_enable[i])}
                for i, (corner, d) in enumerate(zip(STEERED, sensors.steer, strict=True))]
        if "umbilical" not in telemetry:
            u = sensors.umbilical
            telemetry["umbilical"] = None if u is None else {
                "paid_out_m": u.paid_out_m, "length_m": u.length_m, "tension_n": u.tension_n, "taut": u.taut}

    def _telemetry(self) -> dict[str, Any]:
        return dict(self.model.telemetry())

    @staticmethod
    def _heartbeat_state(telemetry: dict[str, Any], setpoints: Setpoints) -> int:
        if setpoints.estop or telemetry.get("estop"):
            return HEARTBEAT_ESTOP
        if telemetry.get("faults"):
            return HEARTBEAT_FAULTED
        if telemetry.get("active"):
            return HEARTBEAT_DRIVING
        return HEARTBEAT_IDLE

    def _watch_silence(self, now: float) -> None:
        """Stop everything once the testbed has been silent for silence_s (wall), once per silence."""
        last = self._last_sync_wall if self.config.clock == "lockstep" else self._last_status_wall
        if self._held is not None:  # the testbed waits for us, it is not silent
            return
        if last is None or last == self._silenced_after or now - last < self.config.silence_s:
            return
        self._silenced_after = last  # once per silence: the next one needs the testbed to speak first
        self.stats.silences += 1
        self._send_estop(ESTOP_SOURCE_SILENCE)
        self._send_setpoints(Setpoints(estop=True), self._tick, heartbeat_state=HEARTBEAT_ESTOP)
        with self._model_lock:
            # One step under the lock: whoever sees "silent" sees the latch too. The model faults the
            # active command and drops the queue; a reset is refused while silent.
            self._testbed = "silent"
            events = self.model.abort(TESTBED_SILENT, {"silent_for_s": round(now - last, 3)}, estop=True)
        self._emit(events)

    # ---- events -------------------------------------------------------------------------------

    def _emit(self, events: list[Event]) -> None:
        with self._emit_lock:
            for event in events:
                self._event_seq += 1
                self._emit_one(event, self._event_seq)

    def _emit_one(self, event: Event, seq: int) -> None:
        """Publish and record one event as number `seq` (the event's own numbers, see `_event_seq`)."""
        obj = {**_event_dict(event), "seq": seq}
        if self.publisher is not None:
            self.publisher.publish_event(obj)
        if self.recorder is not None:
            self.recorder.record_event(obj)
            if event.command_id is not None:
                self.recorder.record("/commands", {"kind": event.kind, "time_s": event.time_s,
                                                   "command_id": event.command_id,
                                                   "command": event.command, "reason": event.reason,
                                                   "client": None, "args": None, "reply": None})

    # ---- sending ------------------------------------------------------------------------------

    def _next_estop_counter(self) -> int:
        self._estop_counter = (self._estop_counter + 1) % COUNTER_MODULO
        return self._estop_counter

    def _encode(self, name: str, signals: dict[str, float | int]) -> can.Message:
        return self.codec.encode(name, signals)

    def _clamp(self, value: float, limit: float) -> float:
        if not math.isfinite(value):
            self.stats.clamped += 1
            return 0.0
        if abs(value) > limit:
            self.stats.clamped += 1
            return math.copysign(limit, value)
        return value

    def _send_estop(self, source: int) -> None:
        self._send([self._encode("ESTOP", {"SOURCE": source, "COUNTER": self._next_estop_counter()})])
        self.stats.estops_sent += 1

    def _send_setpoints(self, sp: Setpoints, tick: int, heartbeat_state: int = HEARTBEAT_IDLE) -> None:
        """ESTOP (if latched), DRIVE_CMD x6, STEER_CMD x4, GATEWAY_HEARTBEAT, in that order."""
        tick24 = max(0, tick) % TICK_MODULO
        frames: list[can.Message] = []
        try:
            if sp.estop:
                frames.append(self._encode("ESTOP", {"SOURCE": ESTOP_SOURCE_LATCHED,
                                                     "COUNTER": self._next_estop_counter()}))
                self.stats.estops_sent += 1
            for i, wheel in enumerate(WHEELS):
                frames.append(self._encode(DRIVE_CMD[wheel], {
                    "RATE_CMD": self._clamp(float(sp.drive_rate_rad_s[i]), DRIVE_RATE_LIMIT_RAD_S),
                    "ENABLE": int(bool(sp.drive_enable[i])), "TICK": tick24}))
            for i, corner in enumerate(STEERED):
                frames.append(self._encode(STEER_CMD[corner], {
                    "ANGLE_CMD": self._clamp(float(sp.steer_angle_rad[i]), STEER_ANGLE_LIMIT_RAD),
                    "ENABLE": int(bool(sp.steer_enable[i])), "TICK": tick24}))
            self._heartbeat_counter = (self._heartbeat_counter + 1) % COUNTER_MODULO
            frames.append(self._encode("GATEWAY_HEARTBEAT", {"TICK": tick24, "STATE": heartbeat_state,
                                                             "COUNTER": self._heartbeat_counter}))
        except (EncodeError, IndexError, TypeError, ValueError):
            self.stats.tick_errors += 1
            return
        self._send(frames)

    def _send(self, frames: list[can.Message]) -> None:
        """Send frames in order under the send lock (one burst on the namespace wire, wire.transport.
        send_frames), recording each that went out on /can/tx."""
        recorder = self.recorder
        with self._send_lock:
            sent = send_frames(self.bus, frames)
            self.stats.send_errors += len(frames) - len(sent)
            for frame in sent:
                self.stats.frames_tx += 1
                if recorder is not None:
                    t_ns = time.time_ns()
                    recorder.record_can("tx", frame.arbitration_id, bytes(frame.data), log_time_ns=t_ns)
                    if self.config.record_decoded:
                        decoded = self.codec.decode(frame)
                        if decoded is not None:
                            recorder.record("/can/decoded", {"dir": "tx", "name": decoded.name,
                                                             "id": decoded.frame_id,
                                                             "signals": decoded.signals}, log_time_ns=t_ns)
