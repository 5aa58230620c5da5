"""The mobility executive: command queue, state checks, fault protection, steer before drive.

One `tick(sensors)` per control tick (geometry.CONTROL_TICK_S). State machine per command:
queued -> started -> (steering: corners slew, wheels wait) -> (driving) -> completed | faulted | rejected.
What each command does lives in its runner (firmware_model.runners); the executive runs the active one.
A fault or a panic stops all motion, latches until `reset()`, and drops the rest of the queue: a sequence
stops on the first fault. Events from `submit` (accepted/rejected) come out of the next `tick`.
The model has no I/O and no clock: time is `Sensors.time_s`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from firmware_model import geometry, kinematics
from firmware_model.commands import COMMAND_SPECS, COMMAND_TYPES, Command, command_args
from firmware_model.config import ModelConfig
from firmware_model.errors import FirmwareError
from firmware_model.estimation import PoseEstimator
from firmware_model.interface import DriveStatus, Event, Sensors, Setpoints, SteerStatus
from firmware_model.motion import MotionFault, Rover, StartRefused
from firmware_model.runners import Runner, runner_for

__all__ = ["Ack", "MobilityModel", "ModelConfig", "SensorsError"]

_STOPPED_RATES = (0.0,) * len(geometry.WHEELS)
_ALL_DRIVES = (True,) * len(geometry.WHEELS)
_ALL_CORNERS = (True,) * len(geometry.STEERED)


class SensorsError(FirmwareError, ValueError):
    """A Sensors snapshot the model cannot use (wrong node count, non-finite time)."""


@dataclass(frozen=True)
class Ack:
    """The answer to `submit`: accepted with an id, or rejected with the reason."""

    accepted: bool
    command_id: int | None
    reason: str = ""


class MobilityModel:
    """The mobility flight software: submit commands, tick with sensors, get setpoints and events."""

    def __init__(self, config: ModelConfig | None = None) -> None:
        self.config = config or ModelConfig()
        self._next_id = 1
        self._queue: list[Runner] = []
        self._active: Runner | None = None
        self._pending: list[Event] = []
        self._estop = False
        self._faults: list[str] = []
        self._begin_run()

    def _begin_run(self) -> None:
        """The rover's state at the start of a run: at the configured start pose, nothing heard, no wear.
        Also on a restarted testbed (tick and sim time from zero: the emulator began a new run at its
        start pose), so what ran before cannot change what runs next. The latch, the faults and the
        command ids are not part of it: they carry over (a restart is latched until a reset)."""
        x, y, h = self.config.start_pose
        self._rover = Rover(self.config, PoseEstimator(x_m=x, y_m=y, heading_rad=h,
                                                       steer_backlash_rad=self.config.steer_wear_backlash_rad))
        self._first_tick_s: float | None = None
        self._heard_drive: list[float | None] = [None] * len(geometry.WHEELS)
        self._heard_steer: list[float | None] = [None] * len(geometry.STEERED)
        self._stall_s = [0.0] * len(geometry.WHEELS)
        self._last_rates: tuple[float, ...] = _STOPPED_RATES
        self._last_steer_target: tuple[float, ...] = (0.0,) * len(geometry.STEERED)
        self._steer_cmd_deg = 0.0
        """Steer wear from the commands: sum over the corners of |change of the commanded angle| (deg)."""

    # ------------------------------------------------------------------ public API

    def submit(self, command: Command) -> Ack:
        """Validate a parsed command against the rover's state and queue it; nothing moves until `tick`."""
        if not isinstance(command, tuple(COMMAND_TYPES.values())):
            return self._reject(None, f"not a command: {command!r} (use parse_command)")
        runner = runner_for(self._next_id, command)
        reason = self._state_refusal(runner, projected=True)
        if reason:
            return self._reject(command, reason)
        self._next_id += 1
        self._queue.append(runner)
        self._pending.append(Event("accepted", self._rover.time_s, runner.command_id, command.name,
                                   detail={"args": command_args(command)}))
        return Ack(True, runner.command_id, "")

    def tick(self, sensors: Sensors) -> tuple[Setpoints, list[Event]]:
        """Advance one control tick: estimate, check faults, run the active command, return setpoints."""
        sensors = _sanitized(sensors)
        if sensors.testbed_restarted:
            self._begin_run()
        rover = self._rover
        rover.time_s = sensors.time_s
        if self._first_tick_s is None:
            self._first_tick_s = sensors.time_s
        events, self._pending = self._pending, []
        for fix in rover.est.update(sensors, apply_vo=rover.vo):
            events.append(Event("vo_fix", rover.time_s, detail={
                "x": fix.x_m, "y": fix.y_m, "heading": fix.heading_rad, "fix_time_s": fix.time_s}))
        self._note_heard(sensors)
        rover.hazards = sensors.hazards
        rover.umbilical = sensors.umbilical
        if self._estop or self._faults:
            return self._stopped(), events
        try:
            moving = self._active is not None and self._active.segment is not None
            if moving:
                self._check_faults(sensors)
            wheels = self._run(events)
            if not moving and self._active is not None and self._active.segment is not None:
                self._check_faults(sensors)  # a command that starts on a fault already there never moves
            return self._setpoints(wheels), events
        except MotionFault as fault:
            events.extend(self._latch_fault(fault.reason, fault.detail))
            return self._stopped(), events

    def panic(self, source: str) -> list[Event]:
        """Panic stop from anyone: latch ESTOP, fault the active command ("panic stop"), drop the queue."""
        events = [Event("panic", self._rover.time_s, reason="panic stop", detail={"source": str(source)})]
        if not self._estop:
            self._estop = True
            events.extend(self._stop_sequence("panic stop", {"source": str(source)}))
        self._last_rates = _STOPPED_RATES
        return events

    def abort(self, reason: str, detail: dict | None = None, estop: bool = False) -> list[Event]:
        """A fault found outside the model (e.g. the gateway hears no testbed): latch `reason` as a fault,
        fault the active command with it and drop the queue; with `estop`, also latch the panic stop."""
        if estop:
            self._estop = True
        return self._latch_fault(str(reason), dict(detail or {}))

    def reset(self) -> list[Event]:
        """Clear the panic latch and every latched fault; the queue stays empty until new commands."""
        cleared = {"estop": self._estop, "faults": list(self._faults)}
        self._estop = False
        self._faults = []
        self._stall_s = [0.0] * len(geometry.WHEELS)
        return [Event("reset", self._rover.time_s, reason="reset", detail=cleared)]

    def telemetry(self) -> dict:
        """The model's state as a JSON-ready dict (site frame, m, rad, deg for wear)."""
        rover = self._rover
        active = None
        if self._active is not None:
            a = self._active
            active = {"id": a.command_id, "command": a.command.name, "args": command_args(a.command),
                      "progress": round(min(1.0, max(0.0, a.progress)), 6)}
        return {
            "time_s": rover.time_s,
            "pose": self._pose_dict(),
            "goal": None if rover.goal is None else [rover.goal[0], rover.goal[1]],
            "wear": {"wheel_deg": rover.est.wear.wheel_deg, "steer_deg": rover.est.wear.steer_deg,
                     "steer_cmd_deg": self._steer_cmd_deg},
            "mode": {"guarded": rover.guarded, "vo": rover.vo},
            "faults": list(self._faults),
            "estop": self._estop,
            "active": active,
            "queue": [{"id": r.command_id, "command": r.command.name, "args": command_args(r.command)}
                      for r in self._queue],
            "odometer_m": rover.est.odometer_m,
            "tilt": {"roll": rover.est.roll_rad, "pitch": rover.est.pitch_rad},
        }

    # ------------------------------------------------------------------ state checks

    def _reject(self, command: Command | None, reason: str) -> Ack:
        name = None if command is None else command.name
        self._pending.append(Event("rejected", self._rover.time_s, None, name, reason=reason))
        return Ack(False, None, reason)

    def _projected(self) -> tuple[tuple[float, float] | None, bool, bool]:
        """Goal and GUARDED mode once everything already queued has run, and whether any of it moves."""
        goal, guarded = self._rover.goal, self._rover.guarded
        pending = ([self._active] if self._active else []) + self._queue
        moves_first = any(COMMAND_SPECS[r.command.name].moves for r in pending)
        for r in pending:
            goal, guarded = r.projected(goal, guarded)
        return goal, guarded, moves_first

    def _state_refusal(self, runner: Runner, projected: bool) -> str:
        """Why the rover's state refuses this command now ('' when it does not)."""
        name = runner.command.name
        if self._estop:
            return "panic stop latched: reset first"
        if self._faults:
            return f"faulted ({', '.join(self._faults)}): reset first"
        if projected:
            goal, guarded, moved = self._projected()
        else:
            goal, guarded, moved = self._rover.goal, self._rover.guarded, False
        if runner.needs_goal and goal is None:
            return f"{name}: no navigation goal (send NAV_GOAL first)"
        if moved or not COMMAND_SPECS[name].moves:
            return ""  # the path depends on where earlier commands leave the rover: checked at start
        try:
            path, turning = runner.preview(self._rover, goal)
        except StartRefused as refusal:
            return str(refusal)
        return self._rover.path_refusal(name, path, turning, guarded)

    # ------------------------------------------------------------------ running commands

    def _run(self, events: list[Event]) -> kinematics.WheelCommand | None:
        """Run commands until one needs the actuators this tick (or the queue is empty)."""
        while True:
            if self._active is None:
                if not self._queue:
                    return None
                runner = self._active = self._queue.pop(0)
                events.append(Event("started", self._rover.time_s, runner.command_id, runner.command.name,
                                    detail={"args": command_args(runner.command)}))
                refusal = self._state_refusal(runner, projected=False)
                if not refusal:
                    self._stall_s = [0.0] * len(geometry.WHEELS)
                    try:
                        runner.start(self._rover, events)
                    except StartRefused as exc:
                        refusal = str(exc)
                if refusal:
                    events.extend(self._refuse_start(refusal))
                    return None
            active = self._active
            if not active.done_reason:
                wheels = active.tick(self._rover)
                if wheels is not None:
                    return wheels
            events.append(self._completed(active))

    def _completed(self, active: Runner) -> Event:
        self._active = None
        return Event("completed", self._rover.time_s, active.command_id, active.command.name,
                     reason=active.finish(), detail={"pose": self._pose_dict(), **active.finish_detail()})

    def _refuse_start(self, reason: str) -> list[Event]:
        a = self._active
        assert a is not None
        self._active = None
        dropped = [r.command_id for r in self._queue]
        self._queue.clear()
        return [Event("rejected", self._rover.time_s, a.command_id, a.command.name, reason=reason,
                      detail={"dropped": dropped})]

    # ------------------------------------------------------------------ setpoints

    def _setpoints(self, wheels: kinematics.WheelCommand | None) -> Setpoints:
        """Steer before drive: wheels wait at zero until every corner is within tolerance of its target."""
        if wheels is None or self._active is None or self._active.segment is None:
            self._last_rates = _STOPPED_RATES
            return Setpoints(steer_angle_rad=self._last_steer_target)
        seg = self._active.segment
        self._steer_cmd_deg += math.degrees(sum(
            abs(new - old) for new, old in zip(wheels.steer_rad, self._last_steer_target, strict=True)))
        self._last_steer_target = wheels.steer_rad
        if not seg.steered:
            cfg = self.config
            measured = self._rover.est.steer_angles
            reached = all(m is not None and abs(m - t) <= cfg.steer_tolerance_rad
                          for m, t in zip(measured, wheels.steer_rad, strict=True))
            if reached:
                seg.steered = True
                self._stall_s = [0.0] * len(geometry.WHEELS)
            elif self._rover.time_s - seg.started_s > cfg.steer_timeout_s:
                late = [n for n, m, t in zip(geometry.STEERED, measured, wheels.steer_rad, strict=True)
                        if m is None or abs(m - t) > cfg.steer_tolerance_rad]
                raise MotionFault("steer_timeout", {"corners": late, "limit_s": cfg.steer_timeout_s})
            else:
                self._last_rates = _STOPPED_RATES
                return Setpoints(drive_rate_rad_s=self._last_rates, drive_enable=_ALL_DRIVES,
                                 steer_angle_rad=wheels.steer_rad, steer_enable=_ALL_CORNERS)
        self._last_rates = wheels.drive_rate_rad_s
        return Setpoints(drive_rate_rad_s=wheels.drive_rate_rad_s, drive_enable=_ALL_DRIVES,
                         steer_angle_rad=wheels.steer_rad, steer_enable=_ALL_CORNERS)

    def _stopped(self) -> Setpoints:
        self._last_rates = _STOPPED_RATES
        return Setpoints(steer_angle_rad=self._last_steer_target, estop=self._estop)

    # ------------------------------------------------------------------ fault protection

    def _note_heard(self, sensors: Sensors) -> None:
        for i, status in enumerate(sensors.drive):
            if status is not None:
                self._heard_drive[i] = sensors.time_s
        for i, status in enumerate(sensors.steer):
            if status is not None:
                self._heard_steer[i] = sensors.time_s

    def _check_faults(self, sensors: Sensors) -> None:
        """Raise MotionFault for the first fault condition found while a motion is active."""
        cfg = self.config
        est = self._rover.est
        t = sensors.time_s
        since_start = self._first_tick_s if self._first_tick_s is not None else t
        nodes = [(f"DRIVE_{n}", h) for n, h in zip(geometry.WHEELS, self._heard_drive, strict=True)]
        nodes += [(f"STEER_{n}", h) for n, h in zip(geometry.STEERED, self._heard_steer, strict=True)]
        for name, heard in nodes:
            last = heard if heard is not None else since_start
            if t - last > cfg.can_silence_s:
                raise MotionFault("can_silence", {"node": name, "silent_s": t - last})
        for name, status in zip(geometry.WHEELS, sensors.drive, strict=True):
            if status is None:
                continue
            if "stall" in status.faults:
                raise MotionFault("drive_stall", {"wheel": name, "faults": sorted(status.faults)})
            if "overcurrent" in status.faults or abs(status.current_a) > cfg.drive_current_limit_a:
                raise MotionFault("drive_overcurrent", {"wheel": name, "current_a": status.current_a,
                                                        "limit_a": cfg.drive_current_limit_a})
        for name, status in zip(geometry.STEERED, sensors.steer, strict=True):
            if status is None:
                continue
            if "stall" in status.faults:
                raise MotionFault("steer_stall", {"corner": name, "faults": sorted(status.faults)})
            if "overcurrent" in status.faults or abs(status.current_a) > cfg.steer_current_limit_a:
                raise MotionFault("steer_overcurrent", {"corner": name, "current_a": status.current_a,
                                                        "limit_a": cfg.steer_current_limit_a})
        watched = cfg.drive_stall_min_command_ratio * geometry.TOP_WHEEL_RATE_RAD_S
        for i, name in enumerate(geometry.WHEELS):
            commanded = self._last_rates[i]
            measured = est.wheel_rate_rad_s[i]
            if abs(commanded) >= watched and measured is not None and (
                    abs(measured) < cfg.drive_stall_ratio * abs(commanded)):
                self._stall_s[i] += cfg.tick_s
                if self._stall_s[i] >= cfg.drive_stall_s:
                    raise MotionFault("drive_stall", {"wheel": name, "commanded_rad_s": commanded,
                                                      "measured_rad_s": measured})
            else:
                self._stall_s[i] = 0.0
        last_imu = est.last_imu_rx_s if est.last_imu_rx_s is not None else since_start
        if t - last_imu > cfg.imu_stale_s:
            raise MotionFault("imu_stale", {"silent_s": t - last_imu, "limit_s": cfg.imu_stale_s})
        tilt = max(abs(est.roll_rad), abs(est.pitch_rad))
        if tilt > cfg.tilt_limit_rad:
            raise MotionFault("tilt", {"roll_rad": est.roll_rad, "pitch_rad": est.pitch_rad,
                                       "limit_rad": cfg.tilt_limit_rad})
        u = self._rover.umbilical
        turning = self._active is not None and self._active.segment is not None and self._active.segment.turn
        if u is not None and not turning and (u.taut or u.paid_out_m >= u.length_m - cfg.umbilical_margin_m):
            raise MotionFault("umbilical_limit", {"paid_out_m": u.paid_out_m, "length_m": u.length_m,
                                                  "taut": u.taut})

    def _latch_fault(self, reason: str, detail: dict) -> list[Event]:
        if reason not in self._faults:
            self._faults.append(reason)
        return self._stop_sequence(reason, detail)

    def _stop_sequence(self, reason: str, detail: dict) -> list[Event]:
        """Fault the active command (if any) and drop the queue."""
        a, self._active = self._active, None
        dropped = [r.command_id for r in self._queue]
        self._queue.clear()
        self._last_rates = _STOPPED_RATES
        detail = {**detail, "dropped": dropped, "pose": self._pose_dict()}
        time_s = self._rover.time_s
        if a is None:
            return [Event("faulted", time_s, None, None, reason=reason, detail=detail)]
        return [Event("faulted", time_s, a.command_id, a.command.name, reason=reason, detail=detail)]

    def _pose_dict(self) -> dict:
        est = self._rover.est
        return {"x": est.x_m, "y": est.y_m, "heading": geometry.wrap_angle(est.heading_rad)}


def _finite_or_none(status: DriveStatus | SteerStatus | None,
                    fields: tuple[str, ...]) -> DriveStatus | SteerStatus | None:
    if status is None:
        return None
    return status if all(math.isfinite(getattr(status, f)) for f in fields) else None


def _sanitized(sensors: Sensors) -> Sensors:
    """Non-finite readings, and gyro rates beyond the IMU's full scale, count as silence (None), so they can
    never poison the estimate."""
    drive = tuple(_finite_or_none(s, ("angle_rad", "rate_rad_s", "current_a")) for s in sensors.drive)
    steer = tuple(_finite_or_none(s, ("angle_rad", "current_a")) for s in sensors.steer)
    imu = tuple(s for s in sensors.imu if math.isfinite(s.time_s)
                and all(math.isfinite(g) and abs(g) <= geometry.IMU_GYRO_RANGE_RAD_S for g in s.gyro_rad_s)
                and math.isfinite(s.roll_rad) and math.isfinite(s.pitch_rad))
    if len(drive) != len(geometry.WHEELS) or len(steer) != len(geometry.STEERED):
        raise SensorsError(f"Sensors needs {len(geometry.WHEELS)} drive and {len(geometry.STEERED)} steer "
                           f"entries, got {len(drive)} and {len(steer)}")
    if not math.isfinite(sensors.time_s):
        raise SensorsError(f"Sensors.time_s must be finite, got {sensors.time_s!r}")
    vo_fixes = tuple(f for f in sensors.vo_fixes
                     if all(map(math.isfinite, (f.time_s, f.x_m, f.y_m, f.heading_rad))))
    return dataclasses.replace(sensors, drive=drive, steer=steer, imu=imu, vo_fixes=vo_fixes)
