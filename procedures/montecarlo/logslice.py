"""One run's part of a stack's MCAP: a reused stack logs every run into one file, still being written.

`LogTail` follows that file from where it last read, record by complete record (a record still being
written, or a chunk whose header the writer has not filled in yet, is left for the next read), and keeps
the schemas and channels it has seen, opening only the chunks whose message indexes name a channel it
does not know yet. `run_log(records, tail, since_ns)` makes the records a run logged an
MCAP of its own, so a failed run's log can be sent back and read alone (`vstb review`, Foxglove)
however many runs the stack did before it. It copies the recorder's chunks as they are, without
parsing their messages: only a chunk that began before the run is opened, for its messages of the run.

    tail = LogTail(stack.log_path)
    tail.skip()                        # past what earlier runs logged
    ... run ...
    data = run_log(tail.take(), tail, since_ns=run_start_ns)
"""

from __future__ import annotations

import io
import os
import struct
from collections.abc import Iterator, KeysView
from pathlib import Path

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Schema
from mcap.stream_reader import breakup_chunk, get_chunk_data_stream
from mcap.writer import MCAP0_MAGIC

from logs.review import RECORD_HEAD, chunk_header_filled_in

MAGIC_BYTES = 8
"""An MCAP file begins with 8 bytes of magic, then records: opcode (1 byte), length (8, little endian),
content."""
_CHANNEL_ID = struct.Struct("<H")
"""A MessageIndex record's content begins with the channel id it indexes (uint16, the MCAP spec)."""
RUN_LOG_LIBRARY = "vstb montecarlo run log"


class LogTail:
    """Reads the complete records an MCAP file gained since the last read (a live file, or a closed one)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.offset = MAGIC_BYTES
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.rescans = 0
        """How often a take read the file again from its start for a definition (the goal is 0)."""

    def take(self) -> bytes:
        """The records completed since the last read, as they are in the file (chunks whole, with their
        message indexes), up to the end of the data section of a closed file; their schemas and channels
        are kept (a later run's messages use them). A chunk is opened only when its message indexes name
        a channel not known yet (or it has none yet): the recorder writes a channel's definition with its
        first message. A channel still unknown after that had its definition in a chunk read before, and
        the file is read again from its start for definitions (`rescans` counts it)."""
        data, end = self._complete()
        wanted: set[int] = set()
        for item in _definitions(data, end, self.channels.keys(), wanted):
            self._keep(item)
        if wanted - self.channels.keys():
            self.rescans += 1
            everything, _ = self._complete(MAGIC_BYTES, self.offset + end)
            for item in _definitions(everything, len(everything)):
                self._keep(item)
        self.offset += end
        return data[:end]

    def skip(self) -> None:
        """Move past the records completed since the last read (the start of a run: what earlier runs
        logged), keeping their schemas and channels: a 42 MB soak log in 0.5 s of CPU (1.3 s when
        every chunk was opened)."""
        self.take()

    def channel_ids(self, topic: str) -> set[int]:
        """The ids of the channels seen on `topic`."""
        return {i for i, channel in self.channels.items() if channel.topic == topic}

    def _complete(self, offset: int | None = None, stop: int | None = None) -> tuple[bytes, int]:
        """The file from `offset` (default: where the last read ended) to `stop` (default: its end), and
        where its last complete data record ends (a record still being written is left for the next
        read; a closed file's data section ends at DataEnd)."""
        offset = self.offset if offset is None else offset
        try:
            with open(self.path, "rb") as f:
                f.seek(offset)
                data = f.read() if stop is None else f.read(stop - offset)
        except FileNotFoundError:
            return b"", 0
        end = 0
        while end + RECORD_HEAD.size <= len(data):
            opcode, length = RECORD_HEAD.unpack_from(data, end)
            if opcode == Opcode.DATA_END or end + RECORD_HEAD.size + length > len(data):
                break
            if opcode == Opcode.CHUNK and not chunk_header_filled_in(data, end + RECORD_HEAD.size, length):
                break
            end += RECORD_HEAD.size + length
        return data, end

    def _keep(self, item: object) -> None:
        if isinstance(item, Schema):
            self.schemas[item.id] = item
        elif isinstance(item, Channel):
            self.channels[item.id] = item


def _records(data: bytes, end: int) -> Iterator[tuple[int, int, int]]:
    """(opcode, content start, content end) of each record of `data[:end]`."""
    at = 0
    while at + RECORD_HEAD.size <= end:
        opcode, size = RECORD_HEAD.unpack_from(data, at)
        at += RECORD_HEAD.size
        yield opcode, at, at + size
        at += size


def _read(data: bytes, start: int, stop: int) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(data[start:stop]))


def _definitions(data: bytes, end: int, known: KeysView[int] | None = None,
                 wanted: set[int] | None = None) -> list[Schema | Channel]:
    """The schemas and channels in the records of `data[:end]`, at the top level or inside a chunk; every
    other record (messages, their indexes) is stepped over by its head, unread. With `known` (channel
    ids), a chunk whose message indexes name only known channels is not opened, and `wanted` (given with
    it) gains every channel id a message index or a top-level message names."""
    found: list[Schema | Channel] = []
    have = set(known) if known is not None else set()
    records = list(_records(data, end))
    for i, (opcode, start, stop) in enumerate(records):
        if opcode == Opcode.CHUNK:
            named = _indexed_channels(data, records, i + 1) if known is not None else None
            if named is not None and named <= have:
                continue
            stream, length = get_chunk_data_stream(Chunk.read(_read(data, start, stop)))
            inside = _definitions(stream.read(length), length)
            have |= {item.id for item in inside if isinstance(item, Channel)}
            found += inside
        elif opcode == Opcode.SCHEMA:
            found.append(Schema.read(_read(data, start, stop)))
        elif opcode == Opcode.CHANNEL:
            channel = Channel.read(_read(data, start, stop))
            have.add(channel.id)
            found.append(channel)
        elif opcode in (Opcode.MESSAGE_INDEX, Opcode.MESSAGE) and wanted is not None:
            wanted.add(_CHANNEL_ID.unpack_from(data, start)[0])
    return found


def _indexed_channels(data: bytes, records: list[tuple[int, int, int]], at: int) -> set[int] | None:
    """The channel ids of a chunk's message indexes, the records from `records[at]` on (the recorder writes
    them right after their chunk); None when they run to the end of `records`, so some may be still to
    come."""
    named: set[int] = set()
    for opcode, start, _stop in records[at:]:
        if opcode != Opcode.MESSAGE_INDEX:
            return named
        named.add(_CHANNEL_ID.unpack_from(data, start)[0])
    return None


def logged_since(records: bytes, channel_ids: set[int], since_ns: int) -> bool:
    """Whether `records` (a `take`) hold a message on one of `channel_ids` logged at or after `since_ns`,
    by the message indexes the recorder writes after each chunk (no chunk is opened)."""
    for opcode, start, stop in _records(records, len(records)):
        if opcode == Opcode.MESSAGE_INDEX and _CHANNEL_ID.unpack_from(records, start)[0] in channel_ids:
            stream = _read(records, start + _CHANNEL_ID.size, stop)
            for _ in range(stream.read4() // 16):  # (log time uint64, offset uint64) pairs
                log_time, _offset = stream.read8(), stream.read8()
                if log_time >= since_ns:
                    return True
    return False


def run_log(records: bytes, tail: LogTail, since_ns: int = 0) -> bytes:
    """An MCAP (bytes) of what `records` (takes of `tail`) logged at or after `since_ns`: every schema and
    channel `tail` knows (their ids as in the live file), then the chunks that began at or after
    `since_ns` copied whole with their message indexes, and of a chunk that began before and ended after
    it its messages of the run as plain message records. No summary section (the MCAP spec makes it
    optional): a reader reads the file front to back."""
    out = RecordBuilder()
    Header(profile="", library=RUN_LOG_LIBRARY).write(out)
    for schema in tail.schemas.values():
        schema.write(out)
    for channel in tail.channels.values():
        channel.write(out)
    copying_indexes = False
    for opcode, start, stop in _records(records, len(records)):
        if opcode == Opcode.CHUNK:
            chunk = Chunk.read(_read(records, start, stop))
            copying_indexes = chunk.message_start_time >= since_ns
            if copying_indexes:
                out.write(records[start - RECORD_HEAD.size:stop])
            elif chunk.message_end_time >= since_ns:
                for item in breakup_chunk(chunk):
                    if isinstance(item, Message) and item.log_time >= since_ns:
                        item.write(out)
        elif opcode == Opcode.MESSAGE_INDEX:
            if copying_indexes:  # an index belongs to the chunk before it, and only to it as copied
                out.write(records[start - RECORD_HEAD.size:stop])
        elif opcode == Opcode.MESSAGE:
            message = Message.read(_read(records, start, stop), stop - start)
            if message.log_time >= since_ns:
                message.write(out)
    DataEnd(data_section_crc=0).write(out)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(out)
    return MCAP0_MAGIC + out.end() + MCAP0_MAGIC
