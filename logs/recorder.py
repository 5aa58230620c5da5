"""One MCAP file per run, written by a background thread of lower priority so the control tick never
blocks on it, nor waits for a CPU it holds.

Producers (the CAN receive thread, the tick, zenoh handlers) call `record_*`, which only
appends a small tuple to a bounded deque: no serialisation, no I/O, no lock on the hot path.
The writer thread serialises (JSON or the 14-byte `vstb.can` record) and logs into foxglove-sdk's
MCAP writer (`McapSink`), small chunks (32 KiB by default), flushed at least every
`flush_interval_s` (0.25 s default), so a `kill -9` loses at most the chunk being built plus what is
still queued: well under ~1 s.
When the queue is full the record is dropped and counted in `stats.dropped` (the goal is 0).
`close()` drains the queue and writes the summary (statistics, indexes) so readers can seek.
"""

from __future__ import annotations

import collections
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any

import orjson
from foxglove import Channel, Context, Schema, open_mcap
from foxglove.mcap import MCAPCompression, MCAPWriteOptions, MCAPWriter

from logs import schemas
from logs.errors import LogInputError
from wire.priority import lower_thread_priority

DEFAULT_CHUNK_SIZE = 32 * 1024
DEFAULT_FLUSH_INTERVAL_S = 0.25
LOG_FORMAT = "2"
"""Written into every log's "run" metadata as `log_format`. 2 (2026-12-17): /can/decoded is empty unless
the gateway runs with --record-decoded (the raw /can/rx and /can/tx frames hold the same data, decoded by
`vstb review` with the DBC); 1: /can/decoded held every frame."""
DEFAULT_QUEUE_MAX = 500_000
"""Records queued before dropping: about a minute of a saturated bus (8,000 frames/s)."""
WRITER_PASS_S = 0.025
"""How long the writer thread sleeps between passes over the queue (s), unless a flush is asked
(`flush_soon`, close). At a Monte Carlo stack's ~3 ms a tick, one wakeup writes what ~8 ticks queued."""
WRITER_NICE = 10
"""How much lower the writer thread's priority is than its recorder's creator's (Linux nice): writing
the log is throughput work, so a busy CPU (two Monte Carlo stacks on two cores) runs the tick first and
the writer in what is left; the bounded queue holds what waits (`stats.max_queue_depth`)."""

_KIND_CAN = 0
_KIND_JSON = 1
_KIND_ENCODED = 2


@dataclass
class RecorderStats:
    """Counters of one recorder; `dropped` should stay 0."""

    enqueued: int = 0
    written: int = 0
    dropped: int = 0
    flushes: int = 0
    errors: int = 0
    """Records that could not be serialised (bad value); counted and skipped."""
    max_queue_depth: int = 0
    after_close: int = 0
    """Records offered after `close()` (not written; the run's log was already finished)."""


_FIELD_NAMES: dict[type, tuple[str, ...]] = {}
"""Field names per dataclass type, for `_json_default`."""


def _json_default(value: Any) -> Any:
    """JSON for dataclasses, tuples-in-dataclasses and bytes (hex); anything else is an error.

    A dataclass becomes a dict of its fields, one level at a time (the encoder comes back here for a
    nested one): the JSON `asdict` gives, without its deep copy of every value (an IMU sample: 10 us
    instead of 25, every tick)."""
    if is_dataclass(value) and not isinstance(value, type):
        names = _FIELD_NAMES.get(type(value))
        if names is None:
            names = _FIELD_NAMES[type(value)] = tuple(f.name for f in fields(value))
        return {name: getattr(value, name) for name in names}
    if isinstance(value, bytes | bytearray):
        return value.hex()
    if isinstance(value, set | frozenset):
        return sorted(value)
    raise TypeError(f"cannot record a {type(value).__name__} as JSON")


_JSON_OPTIONS = orjson.OPT_NON_STR_KEYS | orjson.OPT_SERIALIZE_NUMPY
"""orjson (compact, UTF-8; ~0.7 us for a pose where the json module took ~9) as `json` would take our
messages: keys that are not strings become strings, numpy scalars and arrays are numbers. It writes a
NaN or an infinity as null (the json module wrote NaN, which no strict JSON reader, Foxglove's
included, accepts)."""


def _encode(message: Any) -> bytes:
    return _dumps(message, _json_default)


def _dumps(message: Any, default: Callable[[Any], Any]) -> bytes:
    """orjson with our options; a message holding an integer beyond 64 bits is written with it as text."""
    try:
        return orjson.dumps(message, default=default, option=_JSON_OPTIONS)
    except TypeError as exc:
        if "64-bit" not in str(exc):
            raise
        return orjson.dumps(_big_ints_as_text(message), default=default, option=_JSON_OPTIONS)


def _big_ints_as_text(value: Any) -> Any:
    """`value` with every integer beyond 64 bits as its decimal text (orjson refuses them): only a bad
    request carries one (a command's args), and its record, what was asked, must still be kept."""
    if isinstance(value, bool):
        return value
    if isinstance(value, int):
        return value if -(2**63) <= value < 2**64 else str(value)
    if isinstance(value, dict):
        return {key: _big_ints_as_text(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_big_ints_as_text(item) for item in value]
    return value


def _json_default_or_str(value: Any) -> Any:
    try:
        return _json_default(value)
    except TypeError:
        return str(value)


def encode_json(message: dict) -> bytes:
    """A message as the compact UTF-8 JSON the recorder writes (dataclasses, bytes, sets as in `record`;
    anything else as its str(), like the ground's payloads), for a producer that sends the same object
    elsewhere too (the gateway's telemetry: encoded once per tick, for zenoh and for the MCAP)."""
    return _dumps(message, _json_default_or_str)


@dataclass
class McapSink:
    """foxglove-sdk's MCAP writer (Rust) on a Context of its own, with a channel per `schemas.TOPICS`
    topic: what the recorder's writer thread logs into (a message costs ~1.4 us there, ~6 us in the
    pure-Python `mcap` Writer). A channel's schema and channel records go into the file with its first
    message; the chunk being written is in the file already, its length filled in when it is done."""

    context: Context
    writer: MCAPWriter
    channels: dict[str, Channel]


def open_mcap_sink(path: str | os.PathLike[str], *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                   compression: MCAPCompression | None = MCAPCompression.Lz4) -> McapSink:
    """Create (or overwrite) the MCAP at `path` with every topic's channel (compression None: none)."""
    context = Context()
    options = MCAPWriteOptions(compression=compression, chunk_size=chunk_size, profile="",
                               compression_threads=0)
    writer = open_mcap(path, allow_overwrite=True, context=context, writer_options=options)
    channels: dict[str, Channel] = {}
    for topic in schemas.TOPICS:
        encoding = "jsonschema" if topic.schema is not None else schemas.CAN_SCHEMA_ENCODING
        schema = Schema(name=topic.schema_name, encoding=encoding, data=schemas.schema_bytes(topic))
        message_encoding = "json" if topic.schema is not None else schemas.CAN_MESSAGE_ENCODING
        channels[topic.name] = Channel(topic.name, schema=schema, message_encoding=message_encoding,
                                       context=context)
    return McapSink(context, writer, channels)


class Recorder:
    """An MCAP writer for one run with a bounded queue and a writer thread.

    `path` is the .mcap file to create (its folder is created). Records are timestamped with
    the wall clock (ns since the Unix epoch) unless the caller gives `log_time_ns`.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        queue_max: int = DEFAULT_QUEUE_MAX,
        compression: MCAPCompression | None = MCAPCompression.Lz4,
        metadata: dict[str, str] | None = None,
    ) -> None:
        if chunk_size < 1024:
            raise LogInputError(f"chunk_size {chunk_size} B is too small; use at least 1024 B")
        if flush_interval_s <= 0:
            raise LogInputError(f"flush_interval_s must be > 0 s, got {flush_interval_s}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stats = RecorderStats()
        self._flush_interval_s = flush_interval_s
        self._queue_max = queue_max
        self._queue: collections.deque[tuple] = collections.deque()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._flush_requested = False
        self._closed = False
        self._close_lock = threading.Lock()
        self._sink = open_mcap_sink(self.path, chunk_size=chunk_size, compression=compression)
        self._writer = self._sink.writer
        self._channels = self._sink.channels
        run = {"log_format": LOG_FORMAT, **{str(k): str(v) for k, v in (metadata or {}).items()}}
        self._writer.write_metadata("run", run)
        now = time.time_ns()
        self._channels["/tf"].log(_encode(schemas.world_to_site(now)), log_time=now)
        self._writer.flush()
        self._attachments: list[tuple[str, str, bytes]] = []
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def attach_at_close(self, name: str, media_type: str, data: bytes) -> None:
        """Write `data` as an MCAP attachment when the log closes (the DBC, the URDF: an old log stays
        decodable). A log cut short by kill -9 has none; its messages are unaffected."""
        self._attachments.append((name, media_type, bytes(data)))

    # ---- producers (any thread; never block) ------------------------------------------------

    def _put(self, item: tuple) -> bool:
        if self._closed:
            self.stats.after_close += 1
            return False
        depth = len(self._queue)
        if depth >= self._queue_max:
            self.stats.dropped += 1
            return False
        self._queue.append(item)
        self.stats.enqueued += 1
        if depth >= self.stats.max_queue_depth:
            self.stats.max_queue_depth = depth + 1
        return True

    def record_can(self, direction: str, arbitration_id: int, data: bytes, *,
                   log_time_ns: int | None = None, flags: int = 0) -> bool:
        """Queue one raw frame for /can/rx (`direction='rx'`) or /can/tx ('tx'). False if dropped."""
        topic = "/can/rx" if direction == "rx" else "/can/tx" if direction == "tx" else None
        if topic is None:
            raise LogInputError(f"CAN direction must be 'rx' or 'tx', got {direction!r}")
        return self._put((_KIND_CAN, self._channels[topic], log_time_ns or time.time_ns(),
                          arbitration_id, bytes(data), flags))

    def record(self, topic: str, message: dict, *, log_time_ns: int | None = None) -> bool:
        """Queue one JSON message (a dict, dataclasses allowed inside) on a known topic."""
        channel = self._channels.get(topic)
        if channel is None:
            raise LogInputError(f"unknown MCAP topic {topic!r}; known: {sorted(schemas.TOPIC_NAMES)}")
        return self._put((_KIND_JSON, channel, log_time_ns or time.time_ns(), message))

    def record_encoded(self, topic: str, payload: bytes, *, log_time_ns: int | None = None) -> bool:
        """Queue a message already encoded as JSON (`encode_json`, or a JSON payload as received) on a
        known JSON topic; written as is, so an object published elsewhere too is serialised once."""
        channel = self._channels.get(topic)
        if channel is None or topic in ("/can/rx", "/can/tx"):
            raise LogInputError(f"unknown JSON MCAP topic {topic!r}; known: {sorted(schemas.TOPIC_NAMES)}")
        if not isinstance(payload, bytes | bytearray):
            raise LogInputError(f"{topic}: an encoded payload must be bytes, got {type(payload).__name__}")
        return self._put((_KIND_ENCODED, channel, log_time_ns or time.time_ns(), bytes(payload)))

    def record_event(self, event: dict, *, log_time_ns: int | None = None) -> bool:
        """Queue a model event as foxglove.Log on /events."""
        t = log_time_ns or time.time_ns()
        return self.record("/events", schemas.event_log(t, event), log_time_ns=t)

    def record_pose(self, which: str, x_m: float, y_m: float, heading_rad: float, *,
                    time_s: float | None = None, z_m: float = 0.0, roll_rad: float = 0.0,
                    pitch_rad: float = 0.0, log_time_ns: int | None = None) -> bool:
        """Queue a rover pose (`which` = 'estimate' or 'truth') on /pose/<which> and /tf."""
        if which not in ("estimate", "truth"):
            raise LogInputError(f"pose must be 'estimate' or 'truth', got {which!r}")
        t = log_time_ns or time.time_ns()
        child = schemas.ESTIMATE_FRAME if which == "estimate" else schemas.TRUTH_FRAME
        kw = {"z_m": z_m, "roll_rad": roll_rad, "pitch_rad": pitch_rad}
        pose = schemas.pose_in_frame(t, x_m, y_m, heading_rad, time_s=time_s, **kw)
        ok = self.record(f"/pose/{which}", pose, log_time_ns=t)
        return self.record("/tf", schemas.frame_transform(t, child, x_m, y_m, heading_rad, **kw),
                           log_time_ns=t) and ok

    # ---- writer thread ------------------------------------------------------------------------

    def _write_one(self, item: tuple) -> None:
        if item[0] == _KIND_CAN:
            _, channel, t, arbitration_id, data, flags = item
            payload = schemas.pack_can(arbitration_id, data, flags)
        elif item[0] == _KIND_ENCODED:
            _, channel, t, payload = item
        else:
            _, channel, t, message = item
            payload = _encode(message)
        channel.log(payload, log_time=t)

    def _drain(self) -> int:
        count = 0
        queue = self._queue
        while queue:
            item = queue.popleft()
            try:
                self._write_one(item)
            except (TypeError, ValueError, OverflowError):
                self.stats.errors += 1
                continue
            count += 1
        self.stats.written += count
        return count

    def flush_soon(self) -> None:
        """Wake the writer thread to put everything queued so far into the file now, not at the next flush
        interval: for a record that ends something a reader of the live file waits for (a test's
        verdict)."""
        self._flush_requested = True
        self._wake.set()

    def _run(self) -> None:
        lower_thread_priority(WRITER_NICE)
        last_flush = time.monotonic()
        while not self._stop.is_set():
            asked = self._flush_requested
            self._flush_requested = False
            self._drain()
            now = time.monotonic()
            if asked or now - last_flush >= self._flush_interval_s:
                self._writer.flush()
                self.stats.flushes += 1
                last_flush = now
            self._wake.wait(WRITER_PASS_S)
            self._wake.clear()
        self._drain()

    # ---- shutdown ---------------------------------------------------------------------------

    def close(self) -> RecorderStats:
        """Drain the queue, write the summary and close the file. Safe to call twice."""
        with self._close_lock:
            if self._closed:
                return self.stats
            self._closed = True
            self._stop.set()
            self._wake.set()
            self._thread.join()
            self._drain()
            for name, media_type, data in self._attachments:
                self._writer.attach(log_time=time.time_ns(), create_time=0, name=name, media_type=media_type,
                                    data=data)
            self._writer.close()
            return self.stats

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
