"""The emulator loop: the VSTB as the gateway sees it, one control tick at a time (DESIGN.md).

Tick k, sim time t = k * tick_s:
  1. IMU sample (if due and not dropped out) and VO fix (if due) on the MAVLink link;
  2. DRIVE_STATUS x6, STEER_STATUS x4, UMBILICAL_STATUS, HAZARD, heartbeats (each 1 s) on CAN,
     from silent nodes nothing;
  3. SYNC(TICK=k, IMU_COUNT, SIM_TIME_MS) closes the burst;
  4. lockstep: take frames until GATEWAY_HEARTBEAT(TICK=k) or the wall timeout (a miss is silence:
     the controllers keep their setpoint until their deadman expires); a GATEWAY_HEARTBEAT(TICK=k,
     STATE=hold) (the gateway is alive and holds tick k, paced lockstep) restarts that timeout
     and is not the answer; realtime: take frames until the tick's wall deadline;
  5. the controllers decide their outputs and the plant steps by tick_s.
Truth goes to `truth_sink` (zenoh `vstb/sim/truth`), never onto the bus or the IMU link.

Requests from `control()` (the `vstb/sim/control` queryable, any thread) are validated at once and
applied at the start of the next tick, so a lockstep run stays repeatable.

`reset` (a conductor's, between tests) starts the run again from a defined state: a fresh plant at
the start pose (truth, odometry, wheel and steer states, umbilical, terrain from the seed), fresh
controller nodes, sensors reseeded, the faults and obstacles the emulator started with, and tick 0.
The gateway hears the tick go back and takes its "testbed restarted" path (latched, re-baselined), so
nothing moves until someone resets and commands it. A reset may carry `plant` fields (the terrain, its
seed and rotation, slip, calibration errors, cable, gyro: vstb_sim.cli.RESET_PLANT_FIELDS) for that run
only: the plant factory's `run_start` builds them, and a reset without them is the command line's again.
"""

from __future__ import annotations

import math
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import can

from firmware_model import geometry
from firmware_model.errors import quote
from vstb_sim.actuators import ActuatorLimits
from vstb_sim.errors import SimInputError
from vstb_sim.faults import FaultSchedule, FaultSpec, make_fault
from vstb_sim.nodes import (
    NodeConfig,
    hazard_frames,
    hazards_in_range,
    make_drive_nodes,
    make_steer_nodes,
)
from vstb_sim.plant import Plant, PlantState
from vstb_sim.sensors import ImuConfig, ImuModel, VoConfig, VoModel
from wire.codec import (
    COUNTER_MODULO,
    DRIVE_CMD,
    DRIVE_STATUS,
    GATEWAY_STATE,
    IMU_COUNT_MODULO,
    NODE_HEARTBEAT,
    NODE_STATE,
    SIM_TIME_MS_MODULO,
    STEER_CMD,
    STEER_STATUS,
    TICK_MODULO,
    Codec,
    EncodeError,
    limits,
    wrap_drive_angle,
)
from wire.transport import send_frames

CRASH_EXIT_CODE = 70
"""Exit status of an injected emulator crash (os._exit, no cleanup)."""
HEARTBEAT_OPERATIONAL = NODE_STATE["operational"]
GATEWAY_HOLD = GATEWAY_STATE["hold"]
"""GATEWAY_HEARTBEAT.STATE of a gateway holding the tick (paced lockstep): keep waiting."""
_DRIVE_RATE_MAX = limits(DRIVE_STATUS["LF"], "RATE")[1]
_STEER_ANGLE_MAX = limits(STEER_STATUS["LF"], "ANGLE")[1]
_STEER_RATE_MAX = limits(STEER_STATUS["LF"], "RATE")[1]
"""Status values are clamped to +- these DBC maxima (rad/s, rad) before encoding."""
_PAID_OUT_RANGE_M = limits("UMBILICAL_STATUS", "PAID_OUT")
_LENGTH_MAX_M = limits("UMBILICAL_STATUS", "LENGTH")[1]
_TENSION_RANGE_N = limits("UMBILICAL_STATUS", "TENSION")
OBSTACLE_RADIUS_RANGE_M = limits("HAZARD", "RADIUS")
"""An obstacle's radius must fit HAZARD.RADIUS: one out of range is refused, never clamped on the wire."""
MAX_FAULT_TIME_S = limits("SYNC", "SIM_TIME_MS")[1] / 1000.0
"""Latest fault time and longest fault duration (s, ~49.7 days): the sim time SYNC.SIM_TIME_MS carries
before it wraps. A fault due later could never come at a time the testbed can name."""
SEED_RANGE = range(2**32)
"""The seeds a run takes (`--seed`, a reset's `seed` and `terrain_seed`)."""
SEED_TEXT = f"{SEED_RANGE.start}..{SEED_RANGE.stop - 1}"
"""SEED_RANGE as a reason quotes it."""
CLOCKS = ("lockstep", "realtime")


PlantFactory = Callable[[tuple[float, float, float], int], Plant]
"""plant_factory(start (x m, y m, heading rad), seed): a fresh plant for a reset, with the umbilical
and terrain the emulator started with (the terrain drawn from `seed`). Raises ValueError for a start
it cannot take (e.g. beyond the cable)."""


class ImuLink(Protocol):
    """What the emulator needs of wire.imu_link.ImuSender."""

    def send_imu(self, sample: Any, yaw_rad: float = 0.0) -> None: ...

    def send_vo_fix(self, fix: Any) -> None: ...

    def send_heartbeat(self) -> None: ...


@dataclass
class EmulatorConfig:
    """Everything about a run that is not the plant (SI units)."""

    clock: str = "lockstep"
    tick_s: float = geometry.CONTROL_TICK_S
    lockstep_timeout_s: float = 0.5
    """Wall time to wait for the tick's GATEWAY_HEARTBEAT (s)."""
    seed: int = 0
    imu: ImuConfig = field(default_factory=ImuConfig)
    vo: VoConfig = field(default_factory=VoConfig)
    nodes: NodeConfig = field(default_factory=NodeConfig)
    limits: ActuatorLimits = field(default_factory=ActuatorLimits)
    hazcam_range_m: float = 4.0
    heartbeat_period_s: float = 1.0

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise SimInputError(f"clock must be one of {', '.join(CLOCKS)}, got {self.clock!r}")
        if not (self.lockstep_timeout_s > 0.0):
            raise SimInputError(f"lockstep timeout must be > 0 s, got {self.lockstep_timeout_s!r}")
        if not (self.hazcam_range_m > 0.0):
            raise SimInputError(f"hazcam range must be > 0 m, got {self.hazcam_range_m!r}")
        self.imu.ticks_per_sample(self.tick_s)  # fail early on a rate the tick cannot carry


@dataclass
class EmulatorStats:
    """Counters of the bus side of the emulator."""

    ticks: int = 0
    frames_tx: int = 0
    frames_rx: int = 0
    send_errors: int = 0
    encode_errors: int = 0
    """Frames not sent because a value did not fit the DBC (reported on stderr, first ten)."""
    receive_errors: int = 0
    commands_rx: int = 0
    heartbeats_rx: int = 0
    hold_heartbeats: int = 0
    """GATEWAY_HEARTBEAT(STATE=hold) for the current tick: each restarted the lockstep wait."""
    stale_heartbeats: int = 0
    """GATEWAY_HEARTBEATs for a tick other than the current one (late answers)."""
    missed_ticks: int = 0
    """Lockstep ticks whose GATEWAY_HEARTBEAT did not come within the timeout."""
    ignored_frames: int = 0
    """Well-formed frames the emulator does not act on (other nodes' traffic)."""
    imu_sent: int = 0
    vo_sent: int = 0
    mavlink_heartbeats_sent: int = 0
    control_requests: int = 0
    control_rejected: int = 0
    imu_errors: int = 0
    """IMU samples or VO fixes not sent because a value did not fit MAVLink (reported, first ten)."""


class Emulator:
    """The VSTB's controllers, sensors and clock around one plant, on one CAN bus."""

    def __init__(
        self,
        plant: Plant,
        bus: can.BusABC,
        *,
        config: EmulatorConfig | None = None,
        codec: Codec | None = None,
        imu_link: ImuLink | None = None,
        faults: FaultSchedule | None = None,
        obstacles: list[tuple[float, float, float]] | None = None,
        truth_sink: Callable[[dict], None] | None = None,
        crash: Callable[[int], None] = os._exit,
        plant_factory: PlantFactory | None = None,
    ) -> None:
        self.plant = plant
        self._next_plant = plant
        """The plant a request queued now applies to: this one, or the one a queued reset swaps in."""
        self._control_lock = threading.Lock()
        """Held while a request that depends on `_next_plant` is checked and queued."""
        self._plant_factory = plant_factory
        self.resets = 0
        """Resets applied (each began a new run at tick 0)."""
        self.bus = bus
        self.config = config or EmulatorConfig()
        self.codec = codec or Codec()
        self.imu_link = imu_link
        self.faults = faults or FaultSchedule()
        self.obstacles: list[tuple[float, float, float]] = list(obstacles or [])
        self._start_faults = list(self.faults.faults)
        self._start_obstacles = list(self.obstacles)
        """What a reset restores: the faults and obstacles the emulator started with."""
        self._start_imu = self.config.imu
        self.truth_sink = truth_sink
        self._crash = crash
        self.stats = EmulatorStats()
        self.tick = 0
        self.drives = make_drive_nodes(self.config.nodes)
        self.steers = make_steer_nodes(self.config.nodes, self.config.limits)
        self._drive_by_msg = {DRIVE_CMD[n.wheel]: n for n in self.drives}
        self._steer_by_msg = {STEER_CMD[n.corner]: n for n in self.steers}
        self._imu = ImuModel(self.config.imu, self.config.seed, self.config.tick_s)
        self._vo = VoModel(self.config.vo, self.config.seed)
        self._heartbeat_counter = dict.fromkeys(NODE_HEARTBEAT, 0)
        self._heartbeat_every = max(1, round(self.config.heartbeat_period_s / self.config.tick_s))
        self._requests: queue.SimpleQueue[dict] = queue.SimpleQueue()
        self._snapshot: dict = {}
        self._snapshot_lock = threading.Lock()
        self._wall_start: float | None = None
        self._hold_seen = False
        self._burst: list[can.Message] = []
        """The frames of the tick's sensor burst, sent together after SYNC."""
        self.tx_log: list[can.Message] | None = None
        """If set to a list, every frame sent is appended (tests compare runs frame for frame)."""

    # -- time ---------------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return self.tick * self.config.tick_s

    # -- one tick -----------------------------------------------------------------------------------
    def begin_tick(self) -> None:
        """Steps 1-3: apply queued requests and due faults, then the sensor burst closed by SYNC."""
        self._apply_requests()  # first: a reset starts this tick at tick 0
        self._burst.clear()  # frames of a tick that raised midway are not this tick's
        t = self.time_s
        if self.faults.any_active("crash", t):
            self._crash(CRASH_EXIT_CODE)
        self._apply_stalls(t)
        state = self.plant.state()
        self._send_imu_and_vo(t, state)
        silent = self.faults.nodes_with("can_silence", t)
        no_heartbeat = self.faults.nodes_with("heartbeat_loss", t) | silent
        dt = self.config.tick_s
        for i, node in enumerate(self.drives):
            signals = node.status(
                t, dt, state.wheel_angle_rad[i], state.wheel_rate_rad_s[i], state.wheel_torque_nm[i]
            )
            if node.name not in silent:
                if math.isfinite(signals["ANGLE"]):  # NaN goes on to encode, which refuses and counts it
                    signals["ANGLE"] = wrap_drive_angle(signals["ANGLE"])
                signals["RATE"] = _clamp(signals["RATE"], _DRIVE_RATE_MAX)
                self._send(DRIVE_STATUS[node.wheel], signals)
        for i, node in enumerate(self.steers):
            signals = node.status(t, dt, state.steer_angle_rad[i], state.steer_rate_rad_s[i])
            if node.name not in silent:
                signals["ANGLE"] = _clamp(signals["ANGLE"], _STEER_ANGLE_MAX)
                signals["RATE"] = _clamp(signals["RATE"], _STEER_RATE_MAX)
                self._send(STEER_STATUS[node.corner], signals)
        if "UMBILICAL" not in silent:
            u = state.umbilical
            self._send(
                "UMBILICAL_STATUS",
                {
                    "PAID_OUT": min(_PAID_OUT_RANGE_M[1], max(_PAID_OUT_RANGE_M[0], u.paid_out_m)),
                    "LENGTH": min(_LENGTH_MAX_M, u.length_m),
                    "TENSION": min(_TENSION_RANGE_N[1], max(_TENSION_RANGE_N[0], u.tension_n)),
                    "TAUT": int(u.taut),
                },
            )
        if "HAZCAM" not in silent:
            seen = hazards_in_range(
                self.obstacles, state.x_m, state.y_m, state.heading_rad, self.config.hazcam_range_m
            )
            for signals in hazard_frames(seen):
                self._send("HAZARD", signals)
        if self.tick % self._heartbeat_every == 0:
            for node, message in NODE_HEARTBEAT.items():
                if node in no_heartbeat:
                    continue
                counter = self._heartbeat_counter[node]
                self._heartbeat_counter[node] = (counter + 1) % COUNTER_MODULO
                self._send(message, {"STATE": HEARTBEAT_OPERATIONAL, "COUNTER": counter})
        self._send(
            "SYNC",
            {
                "TICK": self.tick % TICK_MODULO,
                "IMU_COUNT": self.stats.imu_sent % IMU_COUNT_MODULO,
                "SIM_TIME_MS": round(t * 1000.0) % SIM_TIME_MS_MODULO,
            },
        )
        self._send_burst()
        self._publish_truth(state)

    def finish_tick(self, wall_deadline: float | None = None) -> bool:
        """Steps 4-5: take the gateway's frames, then step the plant. True if the tick was answered.

        `wall_deadline` (time.monotonic) bounds the wait; by default it is the lockstep timeout from
        now (lockstep) or the tick's slot on the wall clock (realtime).
        """
        lockstep = self.config.clock == "lockstep"
        if wall_deadline is None:
            wall_deadline = self._default_deadline()
        self._hold_seen = False
        answered = self._receive_until(wall_deadline, stop_on_heartbeat=lockstep)
        while lockstep and not answered and self._hold_seen:  # the gateway holds tick k: wait on
            self._hold_seen = False
            answered = self._receive_until(time.monotonic() + self.config.lockstep_timeout_s, True)
        if not answered and self.config.clock == "lockstep":
            self.stats.missed_ticks += 1
        t = self.time_s
        state = self.plant.state()
        rates = tuple(n.output(t) for n in self.drives)
        angles = tuple(n.output(t, state.steer_angle_rad[i]) for i, n in enumerate(self.steers))
        new_state = self.plant.step(self.config.tick_s, rates, angles)
        self._imu.accumulate(new_state)
        self.tick += 1
        self.stats.ticks += 1
        return answered

    def run(self, stop: threading.Event | None = None, max_ticks: int | None = None) -> int:
        """Tick until `stop` is set or `max_ticks` ticks ran; returns the number of ticks run."""
        ran = 0
        self._wall_start = time.monotonic() - self.tick * self.config.tick_s
        while (stop is None or not stop.is_set()) and (max_ticks is None or ran < max_ticks):
            self.begin_tick()
            self.finish_tick()
            ran += 1
        return ran

    # -- the control queryable ------------------------------------------------------------------------
    def control(self, request: dict) -> dict:
        """Handle one `vstb/sim/control` request (any thread); the reply object of DESIGN.md."""
        self.stats.control_requests += 1
        try:
            reply = self._control(request)
        except (ValueError, TypeError, KeyError, ArithmeticError) as exc:
            reply = {"status": "rejected", "reason": str(exc) or type(exc).__name__}
        if reply.get("status") != "ok":
            self.stats.control_rejected += 1
        return reply

    def _control(self, request: dict) -> dict:
        if not isinstance(request, dict):
            raise SimInputError(f"request must be a JSON object, got {type(request).__name__}")
        action = request.get("action")
        if action == "state":
            with self._snapshot_lock:
                snap = dict(self._snapshot)
            umbilical = snap.pop("umbilical", None)
            return {
                "status": "ok",
                **snap,
                "umbilical": asdict(umbilical) if umbilical is not None else None,
                "anchor": [self.plant.umbilical.anchor_x_m, self.plant.umbilical.anchor_y_m],
                "cable_length_m": self.plant.umbilical.length_m,
                "faults": [f.as_dict() for f in self.faults.active(snap.get("time_s", 0.0))],
                "obstacles": [list(o) for o in self.obstacles],
                "stats": asdict(self.stats),
                "resets": self.resets,
                "codec": self.codec.stats.as_dict(),
            }
        if action == "move_anchor":
            x, y = _number(request, "x"), _number(request, "y")
            with self._control_lock:
                self._check_tether(x, y)
                self._requests.put({"action": "move_anchor", "x": x, "y": y})
            return {"status": "ok", "applies_at_tick": self.tick + 1, "anchor": [x, y]}
        if action == "inject_fault":
            at_s = request.get("at_s")
            at_s = self.time_s if at_s is None else _number(request, "at_s")
            duration = request.get("duration_s")
            fault = make_fault(
                str(request.get("kind", "")),
                request.get("node"),
                at_s,
                None if duration is None else _number(request, "duration_s"),
            )
            check_fault_time(fault)
            self._requests.put({"action": "inject_fault", "fault": fault})
            return {"status": "ok", "fault": fault.as_dict()}
        if action == "add_obstacle":
            x, y, r = _number(request, "x"), _number(request, "y"), _number(request, "radius")
            check_obstacle(x, y, r, "add_obstacle")
            self._requests.put({"action": "add_obstacle", "obstacle": (x, y, r)})
            return {"status": "ok", "obstacle": [x, y, r]}
        if action == "reset":
            return self._control_reset(request)
        raise SimInputError(
            f"unknown action {quote(action)}: use move_anchor, inject_fault, add_obstacle, reset or state")

    def _control_reset(self, request: dict) -> dict:
        """Validate a reset and build its plant now (this thread); the tick thread swaps it in."""
        if self._plant_factory is None:
            raise SimInputError("reset: this emulator was started without a plant factory")
        start = request.get("start", self._start_pose())
        if not isinstance(start, list | tuple) or len(start) != 3:
            raise SimInputError(f"reset: 'start' must be [x_m, y_m, heading_rad], got {str(start)[:40]}")
        pose = tuple(_number({"action": "reset", "start": v}, "start") for v in start)
        seed = request.get("seed", self.config.seed)
        if not is_seed(seed):
            raise SimInputError(f"reset: 'seed' must be an integer in {SEED_TEXT}, got {str(seed)[:40]}")
        params = request.get("plant")
        obstacles, imu = None, None  # None: the emulator's own (its command line's)
        if params is None:
            plant = self._plant_factory(pose, seed)  # type: ignore[arg-type]  # a ValueError rejects the reset
        else:
            run_start = getattr(self._plant_factory, "run_start", None)
            if not isinstance(params, dict) or run_start is None:
                raise SimInputError(f"reset: 'plant' must be an object of plant fields (and the plant "
                                    f"factory must take them), got {quote(params)}")
            plant, obstacles, imu = run_start(pose, seed, params)  # a ValueError rejects the reset
        with self._control_lock:
            self._next_plant = plant
            self._requests.put({"action": "reset", "plant": plant, "seed": seed, "obstacles": obstacles,
                                "imu": imu})
        reply = {"status": "ok", "applies_after_tick": self.tick, "start": list(pose), "seed": seed}
        return reply if params is None else {**reply, "plant": params}

    def _check_tether(self, x_m: float, y_m: float) -> None:
        """SimInputError unless an anchor at (x, y) (site frame, m) is within the cable's length of the
        rover the request will apply to: the buddies cannot carry the anchor beyond where the cable
        reaches, and the kinematic plant would pull the rover onto the circle (a 1e6 m jump in one tick;
        1e200 m overflowed the terrain). Until it applies the rover moves at most a tick's drive (mm)."""
        plant = self._next_plant
        state, length = plant.state(), plant.umbilical.length_m
        distance = math.hypot(x_m - state.x_m, y_m - state.y_m)
        if not distance <= length:
            raise SimInputError(
                f"move_anchor: 'x', 'y' ({quote(x_m)}, {quote(y_m)}) are {distance:.6g} m from the rover at "
                f"({state.x_m:.3f}, {state.y_m:.3f}) m: the anchor must be within the {length:g} m cable")

    def _start_pose(self) -> list[float]:
        start = getattr(self._plant_factory, "start", (0.0, 0.0, 0.0))
        return [float(v) for v in start]

    def _apply_requests(self) -> None:
        while True:
            try:
                req = self._requests.get_nowait()
            except queue.Empty:
                return
            if req["action"] == "move_anchor":
                self.plant.move_anchor(req["x"], req["y"])
            elif req["action"] == "inject_fault":
                self.faults.add(req["fault"])
            elif req["action"] == "add_obstacle":
                self.add_obstacle(*req["obstacle"])
            elif req["action"] == "reset":
                self._apply_reset(req["plant"], req["seed"], req["obstacles"], req["imu"])

    def _apply_reset(self, plant: Plant, seed: int, obstacles: list | None = None,
                     imu: ImuConfig | None = None) -> None:
        """Begin a new run at tick 0 from the state the emulator started in (see the module docstring).
        Requests queued after the reset still apply; those before it were applied to the old run."""
        old, self.plant = self.plant, plant
        old.close()
        self.config.seed = seed
        self.tick = 0
        self._wall_start = None
        self.drives = make_drive_nodes(self.config.nodes)
        self.steers = make_steer_nodes(self.config.nodes, self.config.limits)
        self._drive_by_msg = {DRIVE_CMD[n.wheel]: n for n in self.drives}
        self._steer_by_msg = {STEER_CMD[n.corner]: n for n in self.steers}
        self.config.imu = self._start_imu if imu is None else imu
        self._imu = ImuModel(self.config.imu, seed, self.config.tick_s)
        self._vo = VoModel(self.config.vo, seed)
        self._heartbeat_counter = dict.fromkeys(NODE_HEARTBEAT, 0)
        self.faults = FaultSchedule(list(self._start_faults))
        # the fresh plant has the terrain's own bodies; a reset's terrain brings its own hazards
        self.obstacles = list(self._start_obstacles if obstacles is None else obstacles)
        self.resets += 1

    def add_obstacle(self, x_m: float, y_m: float, radius_m: float) -> None:
        """An obstacle the hazcams see (and, on the physics plant, a body the rover can hit)."""
        self.obstacles.append((x_m, y_m, radius_m))
        adder = getattr(self.plant, "add_obstacle", None)
        if adder is not None:
            adder(x_m, y_m, radius_m)

    # -- internals ------------------------------------------------------------------------------------
    def _default_deadline(self) -> float:
        now = time.monotonic()
        if self.config.clock == "lockstep":
            return now + self.config.lockstep_timeout_s
        if self._wall_start is None:
            self._wall_start = now - self.tick * self.config.tick_s
        return self._wall_start + (self.tick + 1) * self.config.tick_s

    def _receive_until(self, wall_deadline: float, stop_on_heartbeat: bool) -> bool:
        answered = False
        while True:
            remaining = wall_deadline - time.monotonic()
            if remaining <= 0.0:
                return answered
            try:
                msg = self.bus.recv(timeout=remaining)
            except can.CanError:  # a receive error is as good as silence for the rest of this tick
                self.stats.receive_errors += 1
                return answered
            if msg is None:
                return answered
            if self._on_frame(msg):
                answered = True
                if stop_on_heartbeat:
                    return True

    def _on_frame(self, msg: can.Message) -> bool:
        """Act on one received frame; True when it is this tick's GATEWAY_HEARTBEAT."""
        self.stats.frames_rx += 1
        decoded = self.codec.decode(msg)
        if decoded is None:  # counted in codec.stats and dropped
            return False
        name, sig, t = decoded.name, decoded.signals, self.time_s
        if name in self._drive_by_msg:
            self._drive_by_msg[name].on_command(float(sig["RATE_CMD"]), bool(sig["ENABLE"]), t)
            self.stats.commands_rx += 1
        elif name in self._steer_by_msg:
            self._steer_by_msg[name].on_command(float(sig["ANGLE_CMD"]), bool(sig["ENABLE"]), t)
            self.stats.commands_rx += 1
        elif name == "ESTOP":
            for node in (*self.drives, *self.steers):
                node.on_estop()
        elif name == "ESTOP_RESET":
            for node in (*self.drives, *self.steers):
                node.on_estop_reset()
        elif name == "GATEWAY_HEARTBEAT":
            self.stats.heartbeats_rx += 1
            if int(sig["TICK"]) == self.tick % TICK_MODULO:
                if int(sig["STATE"]) == GATEWAY_HOLD:
                    self.stats.hold_heartbeats += 1
                    self._hold_seen = True
                    return False
                return True
            self.stats.stale_heartbeats += 1
        else:
            self.stats.ignored_frames += 1
        return False

    def _apply_stalls(self, t: float) -> None:
        stalled_drives = self.faults.nodes_with("drive_stall", t)
        stalled_steers = self.faults.nodes_with("steer_stall", t)
        for wheel in geometry.WHEELS:
            self.plant.set_drive_stalled(wheel, f"DRIVE_{wheel}" in stalled_drives)
        for corner in geometry.STEERED:
            self.plant.set_steer_stalled(corner, f"STEER_{corner}" in stalled_steers)

    def _send_imu_and_vo(self, t: float, state: PlantState) -> None:
        if self.tick % self._heartbeat_every == 0 and self.imu_link is not None:
            self.imu_link.send_heartbeat()  # MAVLink HEARTBEAT, 1 Hz of sim time like the CAN heartbeats
            self.stats.mavlink_heartbeats_sent += 1
        if self._imu.due(self.tick):
            if self.faults.any_active("imu_dropout", t):
                self._imu.drop()
            else:
                sample = self._imu.sample(state)
                if self.imu_link is None or self._send_mavlink("IMU sample", self.imu_link.send_imu, sample):
                    self.stats.imu_sent += 1
        fix = self._vo.fix_if_due(state)
        if fix is not None and (
            self.imu_link is None or self._send_mavlink("VO fix", self.imu_link.send_vo_fix, fix)
        ):
            self.stats.vo_sent += 1

    def _send_mavlink(self, what: str, send: Callable[[Any], None], item: Any) -> bool:
        """Send one IMU sample or VO fix; False when a value does not fit MAVLink's float32 (e.g. from a
        physics blow-up): say which, drop it, keep ticking, as `_send` does with a CAN frame."""
        try:
            send(item)
        except OverflowError as exc:
            self.stats.imu_errors += 1
            if self.stats.imu_errors <= 10:
                print(f"vstb sim: tick {self.tick}: {what} not sent: {exc}: {item}", file=sys.stderr,
                      flush=True)
            return False
        return True

    def _send(self, name: str, signals: dict) -> None:
        """Encode a frame into this tick's burst (sent by `_send_burst`, closed by SYNC)."""
        try:
            msg = self.codec.encode(name, signals, timestamp=self.time_s)
        except EncodeError as exc:  # e.g. NaN from a physics blow-up: say which, drop it, keep ticking
            self.stats.encode_errors += 1
            if self.stats.encode_errors <= 10:
                print(f"vstb sim: tick {self.tick}: frame not sent: {exc}", file=sys.stderr, flush=True)
            return
        self._burst.append(msg)
        if self.tx_log is not None:
            self.tx_log.append(msg)

    def _send_burst(self) -> None:
        """Put the tick's frames on the bus in order: one datagram on the namespace wire, a frame each on
        CAN (wire.transport.send_frames)."""
        sent = len(send_frames(self.bus, self._burst))
        self.stats.frames_tx += sent
        self.stats.send_errors += len(self._burst) - sent
        self._burst.clear()

    def _publish_truth(self, state: PlantState) -> None:
        truth = {
            "time_s": self.time_s,
            "tick": self.tick,
            "x": state.x_m,
            "y": state.y_m,
            "z": state.z_m,
            "heading": state.heading_rad,
            "roll": state.roll_rad,
            "pitch": state.pitch_rad,
            "wheel_slip": list(state.wheel_slip),
            "anchor": [self.plant.umbilical.anchor_x_m, self.plant.umbilical.anchor_y_m],
        }
        with self._snapshot_lock:  # cheap references; the reply object is built only when asked
            self._snapshot = {
                "tick": self.tick,
                "time_s": self.time_s,
                "truth": truth,
                "umbilical": state.umbilical,
            }
        if self.truth_sink is not None:
            self.truth_sink(truth)


def _clamp(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


def is_seed(value: object) -> bool:
    """True for an integer (not a bool) in SEED_RANGE."""
    return isinstance(value, int) and not isinstance(value, bool) and value in SEED_RANGE


def check_obstacle(x_m: float, y_m: float, radius_m: float, what: str) -> None:
    """SimInputError naming the field unless (x, y) is in the site (|x|, |y| <= geometry.MAX_SITE_COORD_M,
    where goals may lie) and the radius fits HAZARD.RADIUS; `what` (the action or option) leads the reason."""
    for key, value in (("x", x_m), ("y", y_m)):
        if not abs(value) <= geometry.MAX_SITE_COORD_M:
            raise SimInputError(
                f"{what}: {key!r} must be within +-{geometry.MAX_SITE_COORD_M:g} m (the site, "
                f"geometry.MAX_SITE_COORD_M), got {quote(value)}")
    low, high = OBSTACLE_RADIUS_RANGE_M
    if not low < radius_m <= high:
        raise SimInputError(
            f"{what}: 'radius' must be in ({low:g}, {high:g}] m (HAZARD.RADIUS), got {quote(radius_m)}")


def check_fault_time(fault: FaultSpec) -> None:
    """SimInputError naming the field unless the fault's time and duration are within MAX_FAULT_TIME_S."""
    for key, value in (("at_s", fault.at_s), ("duration_s", fault.duration_s)):
        if value is not None and not value <= MAX_FAULT_TIME_S:
            hint = "; omit it for a fault that stays" if key == "duration_s" else ""
            raise SimInputError(
                f"fault {fault.kind}: {key!r} must be at most {MAX_FAULT_TIME_S:g} s (the sim time "
                f"SYNC.SIM_TIME_MS carries{hint}), got {quote(value)}")


def _number(request: dict, key: str) -> float:
    value = request.get(key)
    try:
        ok = not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(float(value))
    except OverflowError:  # an integer too large for a float
        ok = False
    if not ok:
        raise SimInputError(
            f"{quote(request.get('action'))}: {key!r} must be a finite number of metres/seconds, "
            f"got {quote(value)}"
        )
    return float(value)
