"""`Commander`: a minimal gateway stand-in for emulator tests and benchmarks; it answers each SYNC.

Not the gateway: no firmware model, no zenoh. It decodes what the emulator sends (keeping the last
status of each node), and on `answer()` sends the tick's frames in the DESIGN.md order: ESTOP or
ESTOP_RESET if asked, DRIVE_CMD x6, STEER_CMD x4 with TICK=k, then GATEWAY_HEARTBEAT(TICK=k).
Single-threaded use with an in-process Emulator on a virtual bus:

    emu.begin_tick(); cmd.poll(); cmd.answer(); emu.finish_tick()
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import can

from firmware_model import geometry
from vstb_sim.kinematic import wheel_commands_for_arc, wheel_commands_for_turn
from wire.codec import (
    COUNTER_MODULO,
    DRIVE_CMD,
    ESTOP_RESET_SOURCE,
    ESTOP_SOURCE,
    GATEWAY_STATE,
    STEER_CMD,
    AngleUnwrapper,
    Codec,
    Decoded,
)


@dataclass
class Received:
    """What the commander has heard: last status per message name, SYNC ticks, every frame's name."""

    last: dict[str, dict] = field(default_factory=dict)
    sync_ticks: list[int] = field(default_factory=list)
    names: list[str] = field(default_factory=list)
    hazards: list[dict] = field(default_factory=list)
    """HAZARD frames of the latest tick."""


class Commander:
    """Holds wheel rate / steer angle setpoints and sends them once per SYNC."""

    def __init__(self, bus: can.BusABC, codec: Codec | None = None) -> None:
        self.bus = bus
        self.codec = codec or Codec()
        self.rates = [0.0] * len(geometry.WHEELS)
        self.steer = [0.0] * len(geometry.STEERED)
        self.enable = False
        self.received = Received()
        self.unwrap = AngleUnwrapper()
        self._estop = False
        self._reset = False
        self._hazards_started = False
        self.silent = False
        """When True, answer() sends nothing (the gateway went quiet)."""

    # -- setpoints ---------------------------------------------------------------------------------
    def drive_arc(self, speed_m_s: float, curvature_1_m: float = 0.0) -> None:
        rates, steer = wheel_commands_for_arc(speed_m_s, curvature_1_m)
        self.rates, self.steer, self.enable = list(rates), list(steer), True

    def turn_in_place(self, yaw_rate_rad_s: float) -> None:
        rates, steer = wheel_commands_for_turn(yaw_rate_rad_s)
        self.rates, self.steer, self.enable = list(rates), list(steer), True

    def steer_only(self, steer_rad: tuple[float, ...]) -> None:
        """Hold the wheels, steer the corners (as the firmware does before a turn)."""
        self.rates, self.steer, self.enable = [0.0] * len(geometry.WHEELS), list(steer_rad), True

    def stop(self) -> None:
        self.rates = [0.0] * len(geometry.WHEELS)
        self.enable = True

    def estop(self) -> None:
        self._estop = True

    def estop_reset(self) -> None:
        self._reset = True

    # -- bus ---------------------------------------------------------------------------------------
    def poll(self) -> list[Decoded]:
        """Drain the bus (non-blocking); returns what was decoded."""
        out: list[Decoded] = []
        while True:
            msg = self.bus.recv(timeout=0.0)
            if msg is None:
                return out
            d = self._take(msg)
            if d is not None:
                out.append(d)

    def wait_sync(self, timeout_s: float) -> int | None:
        """Block until a SYNC arrives (taking every frame before it); its tick, or None on timeout."""
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0.0:
            msg = self.bus.recv(timeout=remaining)
            if msg is None:
                return None
            d = self._take(msg)
            if d is not None and d.name == "SYNC":
                return int(d.signals["TICK"])
        return None

    def _take(self, msg: can.Message) -> Decoded | None:
        """Decode one frame into `received`; None if it does not decode."""
        d = self.codec.decode(msg)
        if d is not None:
            self._record(d)
        return d

    def _record(self, d: Decoded) -> None:
        self.received.names.append(d.name)
        if d.name == "SYNC":
            self.received.sync_ticks.append(int(d.signals["TICK"]))
            self._hazards_started = False
        elif d.name == "HAZARD":
            if not self._hazards_started:
                self.received.hazards = []
                self._hazards_started = True
            self.received.hazards.append(dict(d.signals))
        if d.name.startswith("DRIVE_STATUS_"):
            signals = dict(d.signals)
            signals["ANGLE"] = self.unwrap.unwrap(d.name, float(signals["ANGLE"]))
            self.received.last[d.name] = signals
        else:
            self.received.last[d.name] = dict(d.signals)

    def answer(self, tick: int | None = None) -> None:
        """Send this tick's frames; `tick` defaults to the last SYNC heard."""
        if self.silent:
            return
        if tick is None:
            if not self.received.sync_ticks:
                raise RuntimeError("no SYNC heard yet: call poll() after the emulator's begin_tick()")
            tick = self.received.sync_ticks[-1]
        frames: list[can.Message] = []
        if self._estop:
            frames.append(self.codec.encode("ESTOP", {"SOURCE": ESTOP_SOURCE["panic_request"], "COUNTER": 0}))
            self._estop = False
        if self._reset:
            frames.append(self.codec.encode("ESTOP_RESET", {"SOURCE": ESTOP_RESET_SOURCE["reset_request"],
                                                            "COUNTER": 0}))
            self._reset = False
        en = int(self.enable)
        for wheel, rate in zip(geometry.WHEELS, self.rates, strict=True):
            frames.append(
                self.codec.encode(DRIVE_CMD[wheel], {"RATE_CMD": round(rate, 4), "ENABLE": en, "TICK": tick})
            )
        for corner, angle in zip(geometry.STEERED, self.steer, strict=True):
            frames.append(
                self.codec.encode(
                    STEER_CMD[corner], {"ANGLE_CMD": round(angle, 4), "ENABLE": en, "TICK": tick}
                )
            )
        frames.append(
            self.codec.encode("GATEWAY_HEARTBEAT", {"TICK": tick, "STATE": GATEWAY_STATE["driving"],
                                                    "COUNTER": tick % COUNTER_MODULO})
        )
        for frame in frames:
            self.bus.send(frame)

    def status(self, name: str) -> dict:
        """The last decoded signals of message `name`; KeyError if it never arrived."""
        return self.received.last[name]
