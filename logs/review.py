"""`vstb review`: what a run's MCAP says happened, read back from the raw records.

The log is read sequentially with mcap's StreamReader (chunks taken whole, then opened one by
one), so a log cut short by `kill -9` is read up to its last complete chunk and the review says
how many bytes at the tail could not be read. Wheel and steer rotation come from the encoder
frames on /can/rx (decoded with the same DBC as the gateway, DRIVE_STATUS angles unwrapped),
not from anything the gateway computed: the review checks the gateway, it does not trust it.
Steer rotation is counted through a backlash of `wire.codec.STEER_WEAR_BACKLASH_RAD` (a reading
dithering by one count while the corner holds is not rotation); the plain sum of |change| is kept
beside it as `steer_raw_deg`.
"""

from __future__ import annotations

import bisect
import json
import math
import os
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
from mcap.exceptions import McapError, RecordLengthLimitExceeded
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Schema, Statistics
from mcap.stream_reader import StreamReader, breakup_chunk

from firmware_model.geometry import STEERED, WHEEL_POSITION_M, WHEELS
from logs import schemas
from logs.errors import LogError
from wire.codec import (
    DRIVE_STATUS,
    FAULT_BIT,
    STEER_STATUS,
    STEER_WEAR_BACKLASH_RAD,
    AngleUnwrapper,
    Codec,
    frame_id,
)

_WHEEL_OF_STATUS = {name: wheel for wheel, name in DRIVE_STATUS.items()}
_CORNER_OF_STATUS = {name: corner for corner, name in STEER_STATUS.items()}
_ESTOP_ID = frame_id("ESTOP")
_FAULT_LABELS = {bit: name.replace("_", " ") for name, bit in sorted(FAULT_BIT.items(), key=lambda kv: kv[1])}
"""FAULT bit -> the label the review prints ("estop latched"), in bit order."""

CHUNK_BEING_WRITTEN = 0xFFFF_FFFF_FFFF_FFFF
"""The length the recorder's MCAP writer (foxglove-sdk, Rust `mcap`) gives the chunk it is writing, and
its sizes in the chunk's header, until it is done: what a log cut by kill -9 ends with."""
RECORD_HEAD = struct.Struct("<BQ")
"""An MCAP record: opcode (1 byte), length (8, little endian), content."""
_CHUNK_HEAD = struct.Struct("<QQQII")
"""A Chunk's content begins: message start and end time, uncompressed size (uint64), its CRC, the length
of the compression name (uint32); then the name, the compressed size (uint64) and the records."""


def chunk_header_filled_in(data: bytes, start: int, length: int) -> bool:
    """Whether the chunk whose content is `data[start:start + length]` (at least its header there) has its
    header filled in. The writer finishes a chunk in two writes, its record length and then its header
    (strace: 9 bytes, then 43): read between the two, a chunk has its right length and a header whose
    sizes still say CHUNK_BEING_WRITTEN."""
    if length < _CHUNK_HEAD.size or start + _CHUNK_HEAD.size > len(data):
        return False
    _start, _end, uncompressed_size, _crc, name_length = _CHUNK_HEAD.unpack_from(data, start)
    at = start + _CHUNK_HEAD.size + name_length
    if uncompressed_size == CHUNK_BEING_WRITTEN or at + 8 > min(start + length, len(data)):
        return False
    (compressed_size,) = struct.unpack_from("<Q", data, at)
    return compressed_size == start + length - (at + 8)


def _header_being_filled_in(f: Any, offset: int) -> bool:
    """Whether the record at `offset` of the open file `f` is a chunk with its length but not its header."""
    f.seek(offset)
    head = f.read(RECORD_HEAD.size + 4096)
    if len(head) < RECORD_HEAD.size:
        return False
    opcode, length = RECORD_HEAD.unpack_from(head, 0)
    return opcode == Opcode.CHUNK and length != CHUNK_BEING_WRITTEN and \
        not chunk_header_filled_in(head, RECORD_HEAD.size, length)


class ReviewError(LogError, RuntimeError):
    """The file cannot be reviewed at all (missing, not an MCAP); the message says which and why."""


MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The 8 bytes every MCAP file starts with (MCAP specification, "Magic")."""


def check_log_file(path: str | os.PathLike[str]) -> Path:
    """The path, if it names a file that starts as an MCAP; ReviewError saying what it is otherwise
    (missing, a directory, empty, or another kind of file)."""
    p = Path(path)
    if p.is_dir():
        raise ReviewError(f"{p} is a directory, not an MCAP log file")
    if not p.exists():
        raise ReviewError(f"no such log file: {p}")
    try:
        with open(p, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise ReviewError(f"cannot read {p}: {exc.strerror or exc}") from exc
    if not head:
        raise ReviewError(f"{p} is empty (0 bytes): not an MCAP log")
    if head != MCAP_MAGIC:
        raise ReviewError(f"{p} is not an MCAP file (it does not start with the MCAP magic bytes)")
    return p


@dataclass
class PoseSample:
    """One rover pose in the site frame: testbed time (s), x, y (m), heading (rad)."""

    time_s: float
    x_m: float
    y_m: float
    heading_rad: float
    log_ns: int = 0
    """MCAP log time (ns); used for time_s when the message carried none (NaN until resolved)."""


@dataclass
class LogData:
    """Everything the review extracts from one MCAP, before summarising."""

    path: str
    file_bytes: int = 0
    read_bytes: int = 0
    truncated: bool = False
    tail_error: str = ""
    chunks: int = 0
    bad_chunks: int = 0
    messages: int = 0
    messages_by_topic: Counter = field(default_factory=Counter)
    summary_message_count: int | None = None
    bad_records: int = 0
    first_log_ns: int | None = None
    last_log_ns: int | None = None
    frames_rx: Counter = field(default_factory=Counter)
    frames_tx: Counter = field(default_factory=Counter)
    wheel_rad: dict[str, float] = field(default_factory=lambda: dict.fromkeys(WHEELS, 0.0))
    steer_rad: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STEERED, 0.0))
    """Steer rotation per corner (rad), counted through the backlash (`count_steer`)."""
    steer_raw_rad: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STEERED, 0.0))
    """Sum of |change| of the steer readings per corner (rad), dither included."""
    steer_series: dict[str, list[tuple[float, float]]] = field(
        default_factory=lambda: {corner: [] for corner in STEERED})
    """Per corner (testbed time s, angle rad); read as (log ns, angle), resolved by resolve_times."""
    sync_log: list[tuple[int, float]] = field(default_factory=list)
    """(log_time ns, SIM_TIME s) of every SYNC, in log order."""
    umbilical_max_m: float | None = None
    umbilical_tension_max_n: float | None = None
    node_faults: list[dict] = field(default_factory=list)
    sim_time_s: float | None = None
    sim_time_first_s: float | None = None
    estimate: list[PoseSample] = field(default_factory=list)
    truth: list[PoseSample] = field(default_factory=list)
    telemetry_first_s: float | None = None
    telemetry_last: dict | None = None
    goal: Any = None
    commands: dict[int, dict] = field(default_factory=dict)
    rejected: list[dict] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    verdicts: list[dict] = field(default_factory=list)
    estop_frames: int = 0


class _Reader:
    """Accumulates LogData from records; one instance per file."""

    def __init__(self, data: LogData) -> None:
        self.data = data
        self.codec = Codec()
        self.unwrap = AngleUnwrapper()
        self.topics: dict[int, str] = {}
        self.last_drive: dict[str, float] = {}
        self.last_steer: dict[str, float] = {}
        self.counted_steer: dict[str, float] = {}
        self.last_fault: dict[int, int] = {}

    def message(self, msg: Message) -> None:
        d = self.data
        topic = self.topics.get(msg.channel_id)
        if topic is None:
            d.bad_records += 1
            return
        d.messages += 1
        d.messages_by_topic[topic] += 1
        d.first_log_ns = msg.log_time if d.first_log_ns is None else min(d.first_log_ns, msg.log_time)
        d.last_log_ns = msg.log_time if d.last_log_ns is None else max(d.last_log_ns, msg.log_time)
        try:
            if topic in ("/can/rx", "/can/tx"):
                self._can(topic, msg)
            else:
                self._json(topic, json.loads(msg.data), msg.log_time)
        except (ValueError, KeyError, TypeError) as exc:
            d.bad_records += 1
            d.tail_error = d.tail_error or f"bad record on {topic}: {exc}"

    def _can(self, topic: str, msg: Message) -> None:
        d = self.data
        rec = schemas.unpack_can(msg.data)
        if topic == "/can/tx":
            d.frames_tx[rec.arbitration_id] += 1
            if rec.arbitration_id == _ESTOP_ID:
                d.estop_frames += 1
            return
        d.frames_rx[rec.arbitration_id] += 1
        decoded = self.codec.decode(can.Message(arbitration_id=rec.arbitration_id, data=rec.data,
                                                dlc=rec.dlc, is_extended_id=False))
        if decoded is None:
            return
        s = decoded.signals
        if decoded.name == "SYNC":
            d.sim_time_s = float(s["SIM_TIME_MS"]) / 1000.0
            d.sync_log.append((msg.log_time, d.sim_time_s))
            if d.sim_time_first_s is None:
                d.sim_time_first_s = d.sim_time_s
        elif decoded.name in _WHEEL_OF_STATUS:
            wheel = _WHEEL_OF_STATUS[decoded.name]
            angle = self.unwrap.unwrap(wheel, float(s["ANGLE"]))
            if wheel in self.last_drive:
                d.wheel_rad[wheel] += abs(angle - self.last_drive[wheel])
            self.last_drive[wheel] = angle
            self._fault(rec.arbitration_id, decoded.name, int(s["FAULT"]), msg.log_time)
        elif decoded.name in _CORNER_OF_STATUS:
            corner = _CORNER_OF_STATUS[decoded.name]
            angle = float(s["ANGLE"])
            if corner in self.last_steer:
                d.steer_raw_rad[corner] += abs(angle - self.last_steer[corner])
                moved, self.counted_steer[corner] = count_steer(self.counted_steer[corner], angle)
                d.steer_rad[corner] += moved
            else:
                self.counted_steer[corner] = angle
            self.last_steer[corner] = angle
            d.steer_series[corner].append((msg.log_time, angle))  # time resolved by resolve_times
            self._fault(rec.arbitration_id, decoded.name, int(s["FAULT"]), msg.log_time)
        elif decoded.name == "UMBILICAL_STATUS":
            paid = float(s["PAID_OUT"])
            tension = float(s["TENSION"])
            d.umbilical_max_m = paid if d.umbilical_max_m is None else max(d.umbilical_max_m, paid)
            d.umbilical_tension_max_n = (tension if d.umbilical_tension_max_n is None
                                         else max(d.umbilical_tension_max_n, tension))

    def _fault(self, frame_id: int, name: str, bits: int, log_ns: int) -> None:
        """Record a node's FAULT bits each time they change to a new non-zero value."""
        previous = self.last_fault.get(frame_id, 0)
        self.last_fault[frame_id] = bits
        if bits and bits != previous:
            labels = [label for bit, label in _FAULT_LABELS.items() if bits & bit]
            self.data.node_faults.append({"time_s": None, "log_ns": log_ns, "node": name,
                                          "bits": bits, "faults": labels})

    def _json(self, topic: str, obj: dict, log_ns: int) -> None:
        d = self.data
        if topic in ("/pose/estimate", "/pose/truth"):
            pose = obj["pose"]
            time_s = obj.get("time_s")
            sample = PoseSample(float(time_s) if time_s is not None else math.nan,
                                float(pose["position"]["x"]), float(pose["position"]["y"]),
                                schemas.yaw_of(pose["orientation"]), log_ns)
            (d.estimate if topic == "/pose/estimate" else d.truth).append(sample)
        elif topic == "/telemetry":
            if d.telemetry_first_s is None and obj.get("time_s") is not None:
                d.telemetry_first_s = float(obj["time_s"])
            d.telemetry_last = obj
            if obj.get("goal") is not None:
                d.goal = obj["goal"]
        elif topic == "/commands":
            self._command(obj)
        elif topic == "/events":
            event = obj.get("event") or {"kind": "log", "reason": obj.get("message", "")}
            d.events.append(event)
        elif topic == "/verdicts":
            d.verdicts.append(obj)

    def _command(self, obj: dict) -> None:
        d = self.data
        kind = obj.get("kind")
        reply = obj.get("reply") or {}
        if kind == "request":
            if reply.get("status") == "accepted" and reply.get("command_id") is not None:
                d.commands[int(reply["command_id"])] = {
                    "command_id": int(reply["command_id"]), "command": obj.get("command"),
                    "args": obj.get("args"), "client": obj.get("client"), "time_s": obj.get("time_s"),
                    "status": "accepted", "reason": "",
                }
            else:
                d.rejected.append({"command": obj.get("command"), "args": obj.get("args"),
                                   "client": obj.get("client"), "time_s": obj.get("time_s"),
                                   "status": "rejected", "reason": reply.get("reason", "")})
            return
        command_id = obj.get("command_id")
        if command_id is None:
            return
        entry = d.commands.setdefault(int(command_id), {
            "command_id": int(command_id), "command": obj.get("command"), "args": None, "client": None,
            "time_s": obj.get("time_s"), "status": "accepted", "reason": ""})
        if kind in ("started", "completed", "faulted", "rejected"):
            entry["status"] = kind
            if obj.get("reason"):
                entry["reason"] = obj["reason"]
            entry[f"{kind}_s"] = obj.get("time_s")


def count_steer(counted_rad: float, angle_rad: float,
                backlash_rad: float = STEER_WEAR_BACKLASH_RAD) -> tuple[float, float]:
    """One steer reading through the backlash (a play operator): (rotation counted, new counted angle).

    The counted angle follows the reading only once it is more than the backlash away, so a reading that
    dithers by a count about a held angle adds nothing, and a real move counts all but the backlash.
    """
    if angle_rad > counted_rad + backlash_rad:
        return angle_rad - backlash_rad - counted_rad, angle_rad - backlash_rad
    if angle_rad < counted_rad - backlash_rad:
        return counted_rad - backlash_rad - angle_rad, angle_rad + backlash_rad
    return 0.0, counted_rad


def resolve_times(data: LogData) -> None:
    """Turn the log times (ns) kept for frames into testbed time (s).

    A status frame belongs to the tick whose SYNC follows it (SYNC closes the burst), so it gets that
    SYNC's SIM_TIME; after the last SYNC, the last one's. With no SYNC at all (realtime hardware) it gets
    wall time since the first record. Poses whose message had no `time_s` are resolved the same way.
    """
    syncs = data.sync_log
    first_ns = data.first_log_ns or 0
    keys = [ns for ns, _ in syncs]

    def at(log_ns: int) -> float:
        if not syncs:
            return (log_ns - first_ns) * 1e-9
        i = bisect.bisect_left(keys, log_ns)
        return syncs[min(i, len(syncs) - 1)][1]

    for corner, pts in data.steer_series.items():
        data.steer_series[corner] = [(at(t), a) for t, a in pts]
    for fault in data.node_faults:
        fault["time_s"] = round(at(fault.pop("log_ns")), 3)
    for series in (data.estimate, data.truth):
        for p in series:
            if math.isnan(p.time_s):
                p.time_s = at(p.log_ns)


def read_log(path: str | os.PathLike[str]) -> LogData:
    """Read every recoverable record of an MCAP file into LogData (never raises on a bad tail)."""
    p = check_log_file(path)
    data = LogData(path=str(p), file_bytes=p.stat().st_size)
    reader = _Reader(data)
    footer_seen = False
    with open(p, "rb") as f:
        try:
            records = StreamReader(f, emit_chunks=True, record_size_limit=1 << 30).records
            for record in records:
                data.read_bytes = f.tell()
                if isinstance(record, Schema):
                    continue
                if isinstance(record, Channel):
                    reader.topics[record.id] = record.topic
                elif isinstance(record, Chunk):
                    data.chunks += 1
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception as exc:  # short or corrupt chunk (lz4, CRC, struct): skip it
                        data.bad_chunks += 1
                        data.tail_error = f"unreadable chunk at byte {data.read_bytes}: {exc!r}"
                        continue
                    for item in inner:
                        if isinstance(item, Channel):
                            reader.topics[item.id] = item.topic
                        elif isinstance(item, Message):
                            reader.message(item)
                elif isinstance(record, Message):
                    reader.message(record)
                elif isinstance(record, Statistics):
                    data.summary_message_count = record.message_count
                elif isinstance(record, DataEnd | Footer):
                    footer_seen = footer_seen or isinstance(record, Footer)
        except McapError as exc:
            if data.read_bytes == 0 and data.file_bytes > 0 and "magic" in type(exc).__name__.lower():
                raise ReviewError(f"{p} is not an MCAP file (bad magic)") from exc
            data.tail_error = f"{type(exc).__name__} at byte {data.read_bytes}"
            being_written = f"CHUNK record has length {CHUNK_BEING_WRITTEN} "
            if isinstance(exc, RecordLengthLimitExceeded) and being_written in str(exc):
                data.tail_error = f"a chunk still being written when the log was cut, at byte " \
                                  f"{data.read_bytes}"
        except Exception as exc:  # a record cut in the middle: struct.error, ValueError, ...
            data.tail_error = f"{type(exc).__name__} at byte {data.read_bytes}: {exc}"
            if _header_being_filled_in(f, data.read_bytes):
                data.tail_error = f"a chunk whose header was being filled in when the log was cut, at byte " \
                                  f"{data.read_bytes}"
    if data.read_bytes == 0 and data.messages == 0 and data.file_bytes > 0 and not data.chunks:
        raise ReviewError(f"{p} has no readable MCAP records ({data.tail_error or 'empty'})")
    data.truncated = not footer_seen
    resolve_times(data)
    return data


def _path_length(poses: list[PoseSample]) -> float:
    return sum(math.hypot(b.x_m - a.x_m, b.y_m - a.y_m) for a, b in zip(poses, poses[1:], strict=False))


def _pose_dict(p: PoseSample | None) -> dict | None:
    if p is None:
        return None
    return {"time_s": round(p.time_s, 3), "x": round(p.x_m, 4), "y": round(p.y_m, 4),
            "heading_rad": round(p.heading_rad, 5), "heading_deg": round(math.degrees(p.heading_rad), 3)}


def summarize(data: LogData) -> dict:
    """The review as a JSON-able dict (keys documented in docs/logs.md)."""
    if data.sim_time_s is not None and data.sim_time_first_s is not None:
        duration_s = data.sim_time_s - data.sim_time_first_s
        duration_source = "sim time (SYNC)"
    elif data.telemetry_last is not None and data.telemetry_first_s is not None:
        duration_s = float(data.telemetry_last.get("time_s", 0.0)) - data.telemetry_first_s
        duration_source = "telemetry time"
    else:
        duration_s = ((data.last_log_ns or 0) - (data.first_log_ns or 0)) * 1e-9
        duration_source = "wall clock"
    track = data.truth or data.estimate
    frames_by_id: dict[str, int] = {}
    frame_names: dict[str, str] = {}
    codec = Codec()
    for can_id in sorted(set(data.frames_rx) | set(data.frames_tx)):
        key = f"0x{can_id:03X}"
        frames_by_id[key] = data.frames_rx[can_id] + data.frames_tx[can_id]
        frame_names[key] = codec.name_of(can_id) or "unknown"
    estimate = data.estimate[-1] if data.estimate else None
    truth = data.truth[-1] if data.truth else None
    error_m = (math.hypot(estimate.x_m - truth.x_m, estimate.y_m - truth.y_m)
               if estimate is not None and truth is not None else None)
    panic_events = [e for e in data.events if e.get("kind") == "panic"]
    faults = [{"time_s": e.get("time_s"), "source": "model", "command_id": e.get("command_id"),
               "command": e.get("command"), "reason": e.get("reason", "")}
              for e in data.events if e.get("kind") == "faulted"]
    faults += [{"time_s": f["time_s"], "source": f["node"], "command_id": None, "command": None,
                "reason": ", ".join(f["faults"])} for f in data.node_faults]
    commands = sorted(data.commands.values(), key=lambda c: c["command_id"]) + data.rejected
    lost = max(0, data.file_bytes - data.read_bytes) if data.truncated else 0
    return {
        "log": data.path,
        "duration_s": round(duration_s, 3),
        "duration_source": duration_source,
        "wall_duration_s": round(((data.last_log_ns or 0) - (data.first_log_ns or 0)) * 1e-9, 3),
        "distance_m": round(_path_length(track), 4),
        "distance_source": "truth" if data.truth else "estimate" if data.estimate else "none",
        "distance_estimate_m": round(_path_length(data.estimate), 4),
        "commands": commands,
        "faults": faults,
        "panic_stops": len(panic_events),
        "estop_frames": data.estop_frames,
        "umbilical_max_m": data.umbilical_max_m,
        "umbilical_tension_max_n": data.umbilical_tension_max_n,
        "final": {"estimate": _pose_dict(estimate), "truth": _pose_dict(truth), "goal": data.goal,
                  "estimate_error_m": None if error_m is None else round(error_m, 4)},
        "wheel_deg": round(math.degrees(sum(data.wheel_rad.values())), 2),
        "wheel_deg_by_wheel": {w: round(math.degrees(v), 2) for w, v in data.wheel_rad.items()},
        "steer_deg": round(math.degrees(sum(data.steer_rad.values())), 2),
        "steer_deg_by_corner": {c: round(math.degrees(v), 2) for c, v in data.steer_rad.items()},
        "steer_raw_deg": round(math.degrees(sum(data.steer_raw_rad.values())), 2),
        "frames_by_id": frames_by_id,
        "frame_names": frame_names,
        "frames_rx": sum(data.frames_rx.values()),
        "frames_tx": sum(data.frames_tx.values()),
        "messages_by_topic": dict(sorted(data.messages_by_topic.items())),
        "verdicts": data.verdicts,
        "truncated": data.truncated,
        "recovered_messages": data.messages,
        "summary_message_count": data.summary_message_count,
        "lost_bytes": lost,
        "lost_fraction_of_file": round(lost / data.file_bytes, 4) if data.file_bytes else 0.0,
        "bad_chunks": data.bad_chunks,
        "bad_records": data.bad_records,
        "tail_error": data.tail_error,
    }


def format_text(report: dict) -> str:
    """The review for people: a few aligned lines."""
    lines = [f"log            {report['log']}"]
    if report["truncated"]:
        why = report["tail_error"] or "no footer"
        lines.append(f"TRUNCATED      recovered {report['recovered_messages']} messages; "
                     f"{report['lost_bytes']} bytes at the tail unreadable ({why})")
    else:
        lines.append(f"complete       {report['recovered_messages']} messages "
                     f"(summary says {report['summary_message_count']})")
    lines.append(f"duration       {report['duration_s']:.3f} s ({report['duration_source']}), "
                 f"wall {report['wall_duration_s']:.3f} s")
    lines.append(f"distance       {report['distance_m']:.3f} m ({report['distance_source']})")
    lines.append(f"wheel rotation {report['wheel_deg']:.1f} deg (sum of 6)   "
                 f"steer rotation {report['steer_deg']:.1f} deg (sum of 4; "
                 f"{report['steer_raw_deg']:.1f} counting encoder dither)")
    um = report["umbilical_max_m"]
    lines.append(f"umbilical max  {'n/a' if um is None else f'{um:.3f} m'}")
    lines.append(f"panic stops    {report['panic_stops']} (ESTOP frames sent: {report['estop_frames']})")
    final = report["final"]
    for key in ("estimate", "truth"):
        p = final[key]
        lines.append(f"final {key:<9}" + (" n/a" if p is None else
                     f"x {p['x']:.3f} m  y {p['y']:.3f} m  heading {p['heading_deg']:.2f} deg"))
    error_m = final["estimate_error_m"]
    error_text = "n/a" if error_m is None else f"{error_m:.3f} m"
    lines.append(f"goal           {final['goal']}   estimate error {error_text}")
    lines.append(f"commands       {len(report['commands'])}")
    for c in report["commands"]:
        command_id = c.get("command_id", "-")
        args = ", ".join(f"{k}={v}" for k, v in (c.get("args") or {}).items())
        lines.append(f"  #{command_id!s:<4} {c['command']!s:<14} {c['status']:<10} {c['reason']}"
                     + (f"   ({args})" if args else ""))
    lines.append(f"faults         {len(report['faults'])}")
    for f in report["faults"][:20]:
        lines.append(f"  t={f['time_s']}  {f['source']}: {f['reason']}")
    lines.append("frames by id   " + ", ".join(
        f"{k} {report['frame_names'][k]}={v}" for k, v in report["frames_by_id"].items()))
    for v in report["verdicts"]:
        outcome = "PASS" if v.get("passed") else "FAIL"
        lines.append(f"verdict        {v.get('test')}: {outcome} {v.get('reason', '')}")
    return "\n".join(lines)


def wheel_tracks(poses: list[PoseSample]) -> dict[str, list[tuple[float, float]]]:
    """Each wheel's ground track (site x, y in m) from rover poses and geometry.WHEEL_POSITION_M."""
    tracks: dict[str, list[tuple[float, float]]] = {w: [] for w in WHEELS}
    for p in poses:
        c, s = math.cos(p.heading_rad), math.sin(p.heading_rad)
        for wheel, (wx, wy) in WHEEL_POSITION_M.items():
            tracks[wheel].append((p.x_m + c * wx - s * wy, p.y_m + s * wx + c * wy))
    return tracks


def plot(data: LogData, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write tracks.png (wheel tracks from above) and heading_steer.png; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    poses = data.truth or data.estimate
    source = "truth" if data.truth else "estimate"
    written: list[Path] = []

    fig, ax = plt.subplots(figsize=(7, 7))
    for wheel, pts in wheel_tracks(poses).items():
        if pts:
            ax.plot([y for _, y in pts], [x for x, _ in pts], lw=1.0,
                    color="tab:orange" if wheel in STEERED else "tab:blue",
                    label=("steered wheels" if wheel == "LF" else "middle wheels" if wheel == "LM" else None))
    if poses:
        ax.plot([p.y_m for p in poses], [p.x_m for p in poses], "k--", lw=0.8,
                label=f"rover origin ({source})")
    if data.estimate and data.truth:
        ax.plot([p.y_m for p in data.estimate], [p.x_m for p in data.estimate], ":", color="tab:green",
                lw=0.8, label="onboard estimate")
    goal = data.goal
    if isinstance(goal, dict) and "x" in goal and "y" in goal:
        goal = (goal["x"], goal["y"])
    if (isinstance(goal, list | tuple) and len(goal) >= 2
            and all(isinstance(v, int | float) for v in goal[:2])):
        ax.plot([goal[1]], [goal[0]], "r*", ms=12, label="goal")
    ax.set_xlabel("y east (m)")
    ax.set_ylabel("x north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)
    ax.set_title(f"Wheel tracks from above ({source})")
    ax.legend(loc="best", fontsize=8)
    path = out / "tracks.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for series, label in ((data.truth, "truth"), (data.estimate, "estimate")):
        if series:
            ax1.plot([p.time_s for p in series], [math.degrees(p.heading_rad) for p in series], label=label)
    ax1.set_ylabel("heading (deg)")
    ax1.grid(True, lw=0.3)
    ax1.legend(fontsize=8)
    for corner, pts in data.steer_series.items():
        if pts:
            ax2.plot([t for t, _ in pts], [math.degrees(a) for _, a in pts], label=corner)
    ax2.set_ylabel("steer angle (deg)")
    ax2.set_xlabel("time (s)")
    ax2.grid(True, lw=0.3)
    ax2.legend(fontsize=8, ncol=4)
    path = out / "heading_steer.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)
    return written


def review(path: str | os.PathLike[str], plot_dir: str | os.PathLike[str] | None = None) -> dict:
    """Read, summarise and optionally plot one log; the dict of `summarize` (+ `plots`)."""
    data = read_log(path)
    report = summarize(data)
    if plot_dir is not None:
        report["plots"] = [str(p) for p in plot(data, plot_dir)]
    return report
