"""`vstb review LOG.mcap --export-can FILE`: a run's raw CAN traffic as a log the CAN tools read.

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

import os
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


def read_can_frames(mcap_path: str | os.PathLike[str]) -> tuple[list[can.Message], bool]:
    """Every raw frame of the MCAP as a `can.Message` (timestamp = log time, s), in log-time order,
    and whether the file was truncated (no footer)."""
    try:
        p = check_log_file(mcap_path)
    except ReviewError as exc:  # the same checks as the review, in the export's error class
        raise ExportError(str(exc)) from None
    topics: dict[int, str] = {}
    frames: list[tuple[int, int, can.Message]] = []
    footer_seen = False

    def take(message: Message) -> None:
        topic = topics.get(message.channel_id)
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
                            take(item)
                elif isinstance(record, Message):
                    take(record)
                elif isinstance(record, Footer):
                    footer_seen = True
        except McapError as exc:
            if not topics:
                raise ExportError(f"{p} is not a readable MCAP file: {type(exc).__name__}: {exc}") from exc
        except Exception:  # a record cut in the middle: keep what was read before it
            pass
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
