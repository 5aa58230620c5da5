"""The CAN codec both sides share: wire/vstb.dbc through cantools.

The database (cantools) holds IDs, layouts, scaling, ranges and value tables (`VAL_`); this module
adds what the control loop needs on top: encoding that refuses out-of-range values with an error
naming the message, signal, value and range, and decoding that never raises (an unknown ID, a wrong
DLC or undecodable data is counted in `Codec.stats` and returns None).

The contract constants other parts need (fault bits, heartbeat states, ESTOP sources, the tick
modulo, setpoint limits) are read here from the DBC, once, and nowhere else:

    FAULT_BIT["stall"] == 0x01          GATEWAY_STATE["hold"] == 4      ESTOP_SOURCE["latched"] == 2
    NODE_STATE["operational"] == 5      TICK_MODULO == 1 << 24          fault_names(0x05) == {"stall", ...}
    frame_id("SYNC") == 0x010           limits("HAZARD", "X") == (-32.768, 32.767)

Physical units are the DBC's: rad, rad/s, A, m, N, ms.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import asdict, dataclass, field
from typing import Any

import can
import cantools
from cantools.database.can import Message as DbcMessage

from firmware_model.geometry import STEERED, WHEELS
from wire.errors import WireError

DEFAULT_DBC_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "vstb.dbc")

DRIVE_CMD: dict[str, str] = {wheel: f"DRIVE_CMD_{wheel}" for wheel in WHEELS}
STEER_CMD: dict[str, str] = {corner: f"STEER_CMD_{corner}" for corner in STEERED}
DRIVE_STATUS: dict[str, str] = {wheel: f"DRIVE_STATUS_{wheel}" for wheel in WHEELS}
STEER_STATUS: dict[str, str] = {corner: f"STEER_STATUS_{corner}" for corner in STEERED}
NODE_HEARTBEAT: dict[str, str] = {
    **{f"DRIVE_{wheel}": f"HEARTBEAT_DRIVE_{wheel}" for wheel in WHEELS},
    **{f"STEER_{corner}": f"HEARTBEAT_STEER_{corner}" for corner in STEERED},
    "UMBILICAL": "HEARTBEAT_UMBILICAL",
    "HAZCAM": "HEARTBEAT_HAZCAM",
}
"""Controller node name (DBC BU_) -> its heartbeat message."""


class DbcError(WireError, RuntimeError):
    """The DBC file is missing or does not parse; the message names the path."""


class EncodeError(WireError, ValueError):
    """A frame cannot be encoded: unknown message, missing/unknown signal, or a value out of range."""


@dataclass
class CodecStats:
    """Decode counters. Drops are counted, never raised into the loop."""

    decoded: int = 0
    unknown_id: int = 0
    """Frames whose ID is not in the DBC (also extended-ID, remote and error frames)."""
    bad_length: int = 0
    """Frames whose DLC differs from the DBC length."""
    bad_data: int = 0
    """Frames cantools could not decode."""

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass(frozen=True)
class Decoded:
    """One decoded frame: physical values (scaled floats; ints for integer signals)."""

    name: str
    frame_id: int
    signals: dict[str, float | int]
    timestamp: float


@dataclass(frozen=True)
class _SignalRange:
    name: str
    minimum: float
    maximum: float
    unit: str


@dataclass(frozen=True)
class _Field:
    """One signal's place in a little-endian frame read as an integer: a precompiled layout."""

    name: str
    shift: int
    mask: int
    sign_bit: int
    """The raw value's sign bit (0 for an unsigned signal)."""
    raw_min: int
    raw_max: int
    conversion: Any
    """cantools' own conversion of this signal (raw_to_scaled, scaled_to_raw): the same values as cantools."""


@dataclass
class _MessageInfo:
    message: DbcMessage
    length: int
    ranges: tuple[_SignalRange, ...]
    signal_names: frozenset[str] = field(default_factory=frozenset)
    fields: tuple[_Field, ...] | None = None
    """The precompiled layout, or None where cantools does the work (big-endian, float, multiplexed)."""


def _compile_layout(message: DbcMessage) -> tuple[_Field, ...] | None:
    """Shift/mask per signal for a message of plain little-endian integer signals, else None.

    cantools packs and unpacks through bitstruct and dicts of formats on every call; for the
    layouts the VSTB DBC uses (Intel byte order, integer raw values) the frame read as one
    little-endian integer gives every signal by a shift and a mask. The scaling stays cantools'
    (`signal.conversion`), so decoded values and encoded bytes are the same as cantools' (a test
    compares them over random frames and values).
    """
    if message.is_multiplexed():
        return None
    fields = []
    for signal in message.signals:
        if signal.byte_order != "little_endian" or signal.is_float:
            return None
        span = 1 << signal.length
        raw_min, raw_max = (-(span >> 1), (span >> 1) - 1) if signal.is_signed else (0, span - 1)
        fields.append(_Field(signal.name, signal.start, span - 1, span >> 1 if signal.is_signed else 0,
                             raw_min, raw_max, signal.conversion))
    return tuple(fields)


def _load_database(path: str) -> cantools.database.can.Database:
    if not os.path.isfile(path):
        raise DbcError(
            f"DBC file not found: {path}; the CAN contract lives in wire/vstb.dbc "
            "(reinstall the package or pass the right path)"
        )
    try:
        database = cantools.database.load_file(path, database_format="dbc", strict=True)
    except Exception as exc:  # cantools raises several parser error types
        raise DbcError(f"DBC file {path} does not parse: {exc}") from exc
    if not isinstance(database, cantools.database.can.Database):
        raise DbcError(f"DBC file {path} is not a CAN database")
    return database


_CONTRACT = _load_database(DEFAULT_DBC_PATH)


def _signal(message: str, signal: str) -> cantools.database.can.Signal:
    return _CONTRACT.get_message_by_name(message).get_signal_by_name(signal)


def _choices(message: str, signal: str) -> dict[str, int]:
    """The DBC value table of `message.signal`: label -> raw value."""
    return {str(label): int(value) for value, label in (_signal(message, signal).choices or {}).items()}


FAULT_BIT: dict[str, int] = _choices("DRIVE_STATUS_LF", "FAULT")
"""Status FAULT bits by name (the same table on every DRIVE_STATUS_* and STEER_STATUS_*)."""
GATEWAY_STATE: dict[str, int] = _choices("GATEWAY_HEARTBEAT", "STATE")
"""GATEWAY_HEARTBEAT.STATE by name; "hold" is not the end of a tick (paced lockstep)."""
NODE_STATE: dict[str, int] = _choices("HEARTBEAT_DRIVE_LF", "STATE")
"""Controller node HEARTBEAT_*.STATE by name (CANopen style)."""
ESTOP_SOURCE: dict[str, int] = _choices("ESTOP", "SOURCE")
"""ESTOP.SOURCE by name: who put the stop on the bus."""
ESTOP_RESET_SOURCE: dict[str, int] = _choices("ESTOP_RESET", "SOURCE")
TICK_MODULO: int = 1 << _signal("SYNC", "TICK").length
"""SYNC.TICK and every *_CMD.TICK carry the tick number modulo this."""
IMU_COUNT_MODULO: int = 1 << _signal("SYNC", "IMU_COUNT").length
"""SYNC.IMU_COUNT carries the count of IMU packets sent modulo this."""
SIM_TIME_MS_MODULO: int = 1 << _signal("SYNC", "SIM_TIME_MS").length
"""SYNC.SIM_TIME_MS carries the sim time (ms) modulo this."""
COUNTER_MODULO: int = 1 << _signal("GATEWAY_HEARTBEAT", "COUNTER").length
"""Every COUNTER signal (ESTOP, ESTOP_RESET, GATEWAY_HEARTBEAT, HEARTBEAT_*) counts modulo this."""
DRIVE_RATE_LIMIT_RAD_S: float = float(_signal("DRIVE_CMD_LF", "RATE_CMD").maximum)
"""Largest |DRIVE_CMD.RATE_CMD| the wire carries (rad/s)."""
STEER_ANGLE_LIMIT_RAD: float = float(_signal("STEER_CMD_LF", "ANGLE_CMD").maximum)
"""Largest |STEER_CMD.ANGLE_CMD| the wire carries (rad)."""
STEER_ANGLE_SCALE_RAD: float = float(_signal("STEER_STATUS_LF", "ANGLE").scale)
"""STEER_STATUS.ANGLE resolution (rad per count)."""
STEER_WEAR_BACKLASH_RAD: float = 1.5 * STEER_ANGLE_SCALE_RAD
"""Steer rotation is counted through this backlash (rad): a reading that comes back by one count while
the corner holds is quantisation dither, not rotation (`vstb review` and the model's wear counter)."""
DRIVE_ANGLE_SCALE_RAD: float = float(_signal("DRIVE_STATUS_LF", "ANGLE").scale)
"""DRIVE_STATUS.ANGLE resolution (rad per count)."""
DRIVE_ANGLE_BITS: int = _signal("DRIVE_STATUS_LF", "ANGLE").length
DRIVE_ANGLE_SPAN_COUNTS = 1 << DRIVE_ANGLE_BITS
DRIVE_ANGLE_SPAN_RAD = DRIVE_ANGLE_SPAN_COUNTS * DRIVE_ANGLE_SCALE_RAD
"""The wire value repeats after this much wheel rotation (rad)."""


@functools.lru_cache(maxsize=256)
def fault_names(fault: int) -> frozenset[str]:
    """The names of the FAULT bits set in a status frame's FAULT value (cached: called per status frame)."""
    return frozenset(name for name, bit in FAULT_BIT.items() if fault & bit)


def limits(message: str, signal: str) -> tuple[float, float]:
    """The DBC's physical (minimum, maximum) of `message.signal`."""
    sig = _signal(message, signal)
    return float(sig.minimum), float(sig.maximum)


def frame_id(name: str) -> int:
    """The 11-bit CAN ID of message `name` in the contract DBC (wire/vstb.dbc)."""
    return int(_CONTRACT.get_message_by_name(name).frame_id)


class Codec:
    """Encode and decode VSTB CAN frames by the DBC; one instance per process is enough."""

    def __init__(self, dbc_path: str = DEFAULT_DBC_PATH) -> None:
        self.dbc_path = dbc_path
        self.database = _load_database(dbc_path)
        self.stats = CodecStats()
        self._by_name: dict[str, _MessageInfo] = {}
        self._by_id: dict[int, _MessageInfo] = {}
        for message in self.database.messages:
            ranges = tuple(
                _SignalRange(
                    signal.name,
                    float(signal.minimum) if signal.minimum is not None else -math.inf,
                    float(signal.maximum) if signal.maximum is not None else math.inf,
                    signal.unit or "",
                )
                for signal in message.signals
            )
            info = _MessageInfo(message, message.length, ranges, frozenset(s.name for s in message.signals),
                                _compile_layout(message))
            self._by_name[message.name] = info
            self._by_id[message.frame_id] = info

    @property
    def message_names(self) -> list[str]:
        """Every message name in the DBC, in ID order."""
        return [info.message.name for _id, info in sorted(self._by_id.items())]

    def frame_id(self, name: str) -> int:
        """The 11-bit CAN ID of message `name`; KeyError naming it if the DBC has none."""
        try:
            return self._by_name[name].message.frame_id
        except KeyError:
            raise KeyError(f"no message {name!r} in {self.dbc_path}") from None

    def name_of(self, frame_id: int) -> str | None:
        """The message name for `frame_id`, or None if the DBC has no such ID."""
        info = self._by_id.get(frame_id)
        return info.message.name if info else None

    def encode(self, name: str, signals: dict[str, float | int], timestamp: float = 0.0) -> can.Message:
        """Encode message `name` from physical values into an 11-bit can.Message.

        Every signal of the message must be given; a value outside the DBC range raises
        EncodeError naming the message, signal, value and range.
        """
        info = self._by_name.get(name)
        if info is None:
            raise EncodeError(f"unknown message {name!r}: not in {self.dbc_path}")
        if len(signals) != len(info.ranges) or not info.signal_names.issuperset(signals):
            unknown = set(signals) - info.signal_names
            if unknown:
                raise EncodeError(f"{name}: unknown signal(s) {sorted(unknown)}; "
                                  f"the message has {sorted(info.signal_names)}")
        for rng in info.ranges:
            if rng.name not in signals:
                raise EncodeError(f"{name}: signal {rng.name} is missing (every signal must be given)")
            value = signals[rng.name]
            if not isinstance(value, int | float):
                raise EncodeError(f"{name}.{rng.name}: value {value!r} is not a number")
            if not (rng.minimum <= value <= rng.maximum):  # also rejects NaN
                unit = f" {rng.unit}" if rng.unit else ""
                raise EncodeError(
                    f"{name}.{rng.name} = {value!r}{unit} is out of range "
                    f"[{rng.minimum:g}, {rng.maximum:g}]{unit}"
                )
        if info.fields is not None:
            data = self._pack(info, name, signals)
        else:
            try:
                data = info.message.encode(signals, scaling=True, padding=False, strict=False)
            except Exception as exc:  # cantools EncodeError or struct errors
                raise EncodeError(f"{name}: cannot encode {signals}: {exc}") from exc
        return can.Message(
            arbitration_id=info.message.frame_id,
            data=data,
            is_extended_id=False,
            dlc=info.length,
            timestamp=timestamp,
        )

    @staticmethod
    def _pack(info: _MessageInfo, name: str, signals: dict[str, float | int]) -> bytes:
        """The frame's bytes by the precompiled layout (what cantools' encode gives, padding=False)."""
        packed = 0
        for f in info.fields or ():
            raw = f.conversion.scaled_to_raw(signals[f.name])
            if not f.raw_min <= raw <= f.raw_max:
                raise EncodeError(f"{name}: cannot encode {signals}: {f.name} raw value {raw} does not fit "
                                  f"[{f.raw_min}, {f.raw_max}]")
            packed |= (raw & f.mask) << f.shift
        return packed.to_bytes(info.length, "little")

    @staticmethod
    def _unpack(info: _MessageInfo, data: bytes) -> dict[str, float | int]:
        """Physical values by the precompiled layout (what cantools' decode gives, decode_choices=False)."""
        whole = int.from_bytes(data, "little")
        values: dict[str, float | int] = {}
        for f in info.fields or ():
            raw = (whole >> f.shift) & f.mask
            if raw & f.sign_bit:
                raw -= f.mask + 1
            values[f.name] = f.conversion.raw_to_scaled(raw, False)
        return values

    def decode(self, msg: can.Message) -> Decoded | None:
        """Decode a received frame; an unknown ID, wrong DLC or bad data is counted and gives None."""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            self.stats.unknown_id += 1
            return None
        info = self._by_id.get(msg.arbitration_id)
        if info is None:
            self.stats.unknown_id += 1
            return None
        data = msg.data
        if msg.dlc != info.length or len(data) != info.length:
            self.stats.bad_length += 1
            return None
        try:
            if info.fields is not None:
                values = self._unpack(info, bytes(data))
            else:
                values = info.message.decode(bytes(data), decode_choices=False, scaling=True)
        except Exception:  # cantools DecodeError and friends: drop, never raise into the loop
            self.stats.bad_data += 1
            return None
        self.stats.decoded += 1
        return Decoded(info.message.name, msg.arbitration_id, values, msg.timestamp)  # type: ignore[arg-type]


def wrap_drive_angle(angle_rad: float) -> float:
    """Map a cumulative wheel angle (rad) into the DRIVE_STATUS.ANGLE wire range.

    The sender (emulator or controller) calls this before encoding: the 32-bit signal wraps like
    an encoder counter, after DRIVE_ANGLE_SPAN_RAD of rotation; `AngleUnwrapper` undoes it.
    """
    counts = round(angle_rad / DRIVE_ANGLE_SCALE_RAD)
    half = DRIVE_ANGLE_SPAN_COUNTS // 2
    wrapped = (counts + half) % DRIVE_ANGLE_SPAN_COUNTS - half
    return wrapped * DRIVE_ANGLE_SCALE_RAD


class AngleUnwrapper:
    """Per-wheel unwrap of DRIVE_STATUS.ANGLE by continuity.

    The rule: between two consecutive frames of one wheel the angle changes by less than half the
    wire span (21474.8 rad, i.e. 5.4 km of travel), so the true change is the wire difference
    taken modulo DRIVE_ANGLE_SPAN_RAD into [-span/2, span/2). The first frame of a wheel is taken
    as is. Work is done in integer counts so nothing drifts over a long campaign.
    """

    def __init__(self) -> None:
        self._last_counts: dict[str, int] = {}
        self._unwrapped_counts: dict[str, int] = {}

    def unwrap(self, wheel: str, angle_rad: float) -> float:
        """The cumulative angle (rad) of `wheel` given its decoded wire ANGLE (rad)."""
        counts = round(angle_rad / DRIVE_ANGLE_SCALE_RAD)
        last = self._last_counts.get(wheel)
        if last is None:
            total = counts
        else:
            half = DRIVE_ANGLE_SPAN_COUNTS // 2
            step = (counts - last + half) % DRIVE_ANGLE_SPAN_COUNTS - half
            total = self._unwrapped_counts[wheel] + step
        self._last_counts[wheel] = counts
        self._unwrapped_counts[wheel] = total
        return total * DRIVE_ANGLE_SCALE_RAD

    def reset(self, wheel: str | None = None) -> None:
        """Forget one wheel's history (or every wheel's): the next frame is taken as is."""
        if wheel is None:
            self._last_counts.clear()
            self._unwrapped_counts.clear()
        else:
            self._last_counts.pop(wheel, None)
            self._unwrapped_counts.pop(wheel, None)
