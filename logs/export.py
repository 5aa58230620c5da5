"""`vstb review LOG.mcap --export-can FILE`: a run's raw CAN traffic as a log the CAN tools read;
`--export-tlog FILE.tlog`: its raw MAVLink (the IMU link) as a telemetry log for MAVProxy, QGroundControl
and pymavlink (`mavutil.mavlink_connection(FILE)`).

The frames of /can/rx and /can/tx are written through python-can's writers (`can.Logger` picks the
writer by the extension): candump `.log` (canplayer replays it, candump -L wrote the same format),
Vector `.asc` (CANalyzer, CANoe) or `.blf`. Each frame keeps its id, data, extended/remote flags and
direction (rx: the gateway received it from the testbed; tx: the gateway sent it), and its timestamp
is the recorder's log time (the bus receive or send time, wall clock since the Unix epoch).

The MCAP is read sequentially like the review does, so a log cut short by `kill -9` exports up to
its last complete chunk (`ExportResult.truncated`). Frames are written in log-time order (stable:
frames with equal times keep their order in the file), because the formats expect times that do not
go back, and the recorder's rx thread and tick may interleave a few microseconds out of order.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Footer, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from logs import schemas
from logs.errors import LogError, LogInputError
from logs.review import ReviewError, check_log_file

CAN_LOG_FORMATS = {".log": "candump", ".asc": "Vector ASC", ".blf": "Vector BLF"}
"""Extension of the export file -> the format python-can writes for it."""

_CAN_TOPICS = {"/can/rx": True, "/can/tx": False}
"""Raw CAN topic -> is_rx (seen from the gateway)."""
MAVLINK_TOPIC = "/mavlink/raw"
TLOG_TIMESTAMP = struct.Struct(">Q")
"""A .tlog record's header: the time in us since the Unix epoch, big-endian (MAVProxy, QGroundControl)."""


class ExportError(LogError, RuntimeError):
    """The MCAP could not be read for export (missing, not an MCAP); the message names the file."""


@dataclass(frozen=True)
class ExportResult:
    """What one export wrote: the file, its format and the frames in it (rx + tx)."""

    path: str
    format: str
    frames: int
    rx: int
    tx: int
    truncated: bool
    """The MCAP had no footer (a killed recorder): the frames are those of its complete chunks."""


def can_log_format(path: str | os.PathLike[str]) -> str:
    """The format an export to `path` writes; LogInputError names the extensions supported."""
    suffix = Path(path).suffix.lower()
    if suffix not in CAN_LOG_FORMATS:
        supported = ", ".join(f"{ext} ({name})" for ext, name in CAN_LOG_FORMATS.items())
        raise LogInputError(f"cannot export CAN to {os.fspath(path)!r}: the extension must be one of "
                            f"{supported}")
    return CAN_LOG_FORMATS[suffix]


def _scan(p: Path, take: Callable[[str | None, Message], None]) -> bool:
    """Read the MCAP at `p` sequentially, calling `take(topic, message)` for every message of every
    complete chunk; returns whether the footer was seen (False: the file was cut short)."""
    try:
        check_log_file(p)
    except ReviewError as exc:  # the same checks as the review, in the export's error class
        raise ExportError(str(exc)) from None
    topics: dict[int, str] = {}
    footer_seen = False
    with open(p, "rb") as f:
        try:
            for record in StreamReader(f, emit_chunks=True, record_size_limit=1 << 30).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception:  # short or corrupt chunk (lz4, CRC, struct): skip it
                        continue
                    for item in inner:
                        if isinstance(item, Channel):
                            topics[item.id] = item.topic
                        elif isinstance(item, Message):
                            take(topics.get(item.channel_id), item)
                elif isinstance(record, Message):
                    take(topics.get(record.channel_id), record)
                elif isinstance(record, Footer):
                    footer_seen = True
        except McapError as exc:
            if not topics:
                raise ExportError(f"{p} is not a readable MCAP file: {type(exc).__name__}: {exc}") from exc
        except Exception:  # a record cut in the middle: keep what was read before it
            pass
    return footer_seen


def read_can_frames(mcap_path: str | os.PathLike[str]) -> tuple[list[can.Message], bool]:
    """Every raw frame of the MCAP as a `can.Message` (timestamp = log time, s), in log-time order,
    and whether the file was truncated (no footer)."""
    frames: list[tuple[int, int, can.Message]] = []

    def take(topic: str | None, message: Message) -> None:
        if topic not in _CAN_TOPICS:
            return
        try:
            rec = schemas.unpack_can(message.data)
        except ValueError:
            return  # a malformed record is not a frame; the review counts it
        frames.append((message.log_time, len(frames), can.Message(
            timestamp=message.log_time * 1e-9,
            arbitration_id=rec.arbitration_id,
            is_extended_id=bool(rec.flags & schemas.CAN_FLAG_EXTENDED),
            is_remote_frame=bool(rec.flags & schemas.CAN_FLAG_REMOTE),
            is_error_frame=bool(rec.flags & schemas.CAN_FLAG_ERROR),
            dlc=rec.dlc,
            data=rec.data,
            is_rx=_CAN_TOPICS[topic],
        )))

    footer_seen = _scan(Path(mcap_path), take)
    frames.sort(key=lambda item: (item[0], item[1]))
    return [msg for _, _, msg in frames], not footer_seen


def export_can(mcap_path: str | os.PathLike[str], out_path: str | os.PathLike[str]) -> ExportResult:
    """Write the raw CAN frames of `mcap_path` to `out_path` in the format its extension names."""
    fmt = can_log_format(out_path)
    frames, truncated = read_can_frames(mcap_path)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with can.Logger(out) as writer:
        for msg in frames:
            writer.on_message_received(msg)
    rx = sum(1 for msg in frames if msg.is_rx)
    return ExportResult(path=str(out), format=fmt, frames=len(frames), rx=rx, tx=len(frames) - rx,
                        truncated=truncated)


@dataclass(frozen=True)
class TlogResult:
    """What one .tlog export wrote: the file, its MAVLink frames, and what was skipped."""

    path: str
    frames: int
    malformed: int
    """/mavlink/raw records that were not JSON with a hex `data` and an integer `wall_time_ns`: skipped."""
    truncated: bool


def read_mavlink_frames(mcap_path: str | os.PathLike[str]) -> tuple[list[tuple[int, bytes]], int, bool]:
    """The /mavlink/raw frames of the MCAP as (receive wall time in us since the Unix epoch, bytes),
    in time order (stable), the count of malformed records, and whether the file was truncated."""
    frames: list[tuple[int, int, bytes]] = []
    malformed = 0

    def take(topic: str | None, message: Message) -> None:
        nonlocal malformed
        if topic != MAVLINK_TOPIC:
            return
        try:
            obj = json.loads(message.data)
            wall_ns = obj["wall_time_ns"]
            data = bytes.fromhex(obj["data"])
            if not isinstance(wall_ns, int) or isinstance(wall_ns, bool) or wall_ns < 0 or not data:
                raise ValueError("bad wall_time_ns or empty frame")
        except (ValueError, TypeError, KeyError):
            malformed += 1
            return
        frames.append((wall_ns // 1000, len(frames), data))

    footer_seen = _scan(Path(mcap_path), take)
    frames.sort(key=lambda item: (item[0], item[1]))
    return [(usec, data) for usec, _, data in frames], malformed, not footer_seen


def export_tlog(mcap_path: str | os.PathLike[str], out_path: str | os.PathLike[str]) -> TlogResult:
    """Write the MCAP's raw MAVLink frames as a .tlog: per frame an 8-byte big-endian timestamp
    (us since the Unix epoch, the receive wall time) then the frame's bytes, MAVProxy's format."""
    if Path(out_path).suffix.lower() != ".tlog":
        raise LogInputError(f"cannot export MAVLink to {os.fspath(out_path)!r}: the file must end in .tlog")
    frames, malformed, truncated = read_mavlink_frames(mcap_path)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as f:
        for usec, data in frames:
            f.write(TLOG_TIMESTAMP.pack(usec))
            f.write(data)
    return TlogResult(path=str(out), frames=len(frames), malformed=malformed, truncated=truncated)
