"""One run's part of a stack's MCAP: a reused stack logs every run into one file, still being written.

`LogTail` follows that file from where it last read, record by complete record (the gateway's
recorder flushes whole chunks; a record still being written is left for the next read), and keeps the
schemas and channels it has seen. `run_log(messages, ...)` writes a run's messages as an MCAP of its
own, with just the schemas and channels they use, so a failed run's log can be sent back and read
alone (`vstb logs review`, Foxglove) however many runs the stack did before it.

    tail = LogTail(stack.log_path)
    tail.skip()                        # past what earlier runs logged
    ... run ...
    data = run_log(tail.read(), tail, since_ns=run_start_ns)
"""

from __future__ import annotations

import io
import os
import struct
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk, get_chunk_data_stream
from mcap.writer import CompressionType, Writer

MAGIC_BYTES = 8
"""An MCAP file begins with 8 bytes of magic, then records: opcode (1 byte), length (8, little endian),
content."""
_RECORD_HEAD = struct.Struct("<BQ")


class LogTail:
    """Reads the complete records an MCAP file gained since the last read (a live file, or a closed one)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.offset = MAGIC_BYTES
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}

    def read(self) -> list[Message]:
        """The messages of the records completed since the last read, in file order; the schemas and
        channels among them are kept (a later run's messages may use them)."""
        data, end = self._complete()
        messages: list[Message] = []
        records = StreamReader(io.BytesIO(data[:end]), skip_magic=True, emit_chunks=True,
                               record_size_limit=1 << 30).records
        try:
            for record in records:
                for item in breakup_chunk(record) if isinstance(record, Chunk) else [record]:
                    if isinstance(item, Message):
                        messages.append(item)
                    else:
                        self._keep(item)
        except EndOfFile:  # the end of the complete records (or the footer's closing magic)
            pass
        self.offset += end
        return messages

    def skip(self) -> None:
        """Move past the records completed since the last read, keeping their schemas and channels but
        not building their messages (the start of a run: what earlier runs logged). Only chunks and
        definitions are parsed, every other record is stepped over by its head: a 38 MB campaign log in
        0.9 s of CPU against `read`'s 5.5 s."""
        data, end = self._complete()
        for item in _definitions(data, end):
            self._keep(item)
        self.offset += end

    def _complete(self) -> tuple[bytes, int]:
        """The file from the offset on, and where its last complete record ends (a record still being
        written is left for the next read)."""
        try:
            with open(self.path, "rb") as f:
                f.seek(self.offset)
                data = f.read()
        except FileNotFoundError:
            return b"", 0
        end = 0
        while end + _RECORD_HEAD.size <= len(data):
            _, length = _RECORD_HEAD.unpack_from(data, end)
            if end + _RECORD_HEAD.size + length > len(data):
                break
            end += _RECORD_HEAD.size + length
        return data, end

    def _keep(self, item: object) -> None:
        if isinstance(item, Schema):
            self.schemas[item.id] = item
        elif isinstance(item, Channel):
            self.channels[item.id] = item


_DEFINITION_OPCODES = (Opcode.CHUNK, Opcode.SCHEMA, Opcode.CHANNEL)


def _definitions(data: bytes, end: int) -> list[Schema | Channel]:
    """The schemas and channels in the records of `data[:end]`, at the top level or inside a chunk; every
    other record (messages, their indexes) is stepped over by its head, unread."""
    found: list[Schema | Channel] = []
    at = 0
    while at + _RECORD_HEAD.size <= end:
        opcode, size = _RECORD_HEAD.unpack_from(data, at)
        at += _RECORD_HEAD.size
        body = ReadDataStream(io.BytesIO(data[at:at + size])) if opcode in _DEFINITION_OPCODES else None
        if opcode == Opcode.CHUNK:
            stream, length = get_chunk_data_stream(Chunk.read(body))
            found += _definitions(stream.read(length), length)
        elif opcode == Opcode.SCHEMA:
            found.append(Schema.read(body))
        elif opcode == Opcode.CHANNEL:
            found.append(Channel.read(body))
        at += size
    return found


def run_log(messages: list[Message], tail: LogTail, since_ns: int = 0) -> bytes:
    """An MCAP (bytes) of the messages logged at or after `since_ns`, with the schemas and channels of
    `tail` they use (ids renumbered), ordered by log time."""
    out = io.BytesIO()
    writer = Writer(out, compression=CompressionType.LZ4)
    writer.start(library="vstb montecarlo run log")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    for message in sorted((m for m in messages if m.log_time >= since_ns), key=lambda m: m.log_time):
        channel = tail.channels.get(message.channel_id)
        if channel is None:  # a message without its channel cannot be read: leave it out
            continue
        if message.channel_id not in channel_ids:
            schema_id = 0
            if channel.schema_id:
                if channel.schema_id not in schema_ids:
                    schema = tail.schemas[channel.schema_id]
                    schema_ids[channel.schema_id] = writer.register_schema(schema.name, schema.encoding,
                                                                           schema.data)
                schema_id = schema_ids[channel.schema_id]
            channel_ids[message.channel_id] = writer.register_channel(
                channel.topic, channel.message_encoding, schema_id, dict(channel.metadata))
        writer.add_message(channel_ids[message.channel_id], message.log_time, message.data,
                           message.publish_time, message.sequence)
    writer.finish()
    return out.getvalue()
