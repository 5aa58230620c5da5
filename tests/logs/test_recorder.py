"""The MCAP recorder: every record lands, schemas are registered, chunks stay small, drops are counted."""

from __future__ import annotations

import io
import json
import time

import pytest
from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader

from logs import schemas
from logs.recorder import WRITER_NICE, Recorder
from wire.priority import MAX_NICE, thread_nice


def test_every_record_lands_on_its_topic_with_its_schema(tmp_path):
    path = tmp_path / "run.mcap"
    with Recorder(path, chunk_size=4096) as rec:
        for i in range(3000):
            rec.record_can("rx", 0x100 + i % 6, bytes([i % 256] * 8))
        for i in range(500):
            rec.record_can("tx", 0x20 + i % 6, bytes(6))
        rec.record("/telemetry", {"time_s": 1.0, "tick": 8, "pose": {"x": 1.0, "y": 2.0, "heading": 0.5}})
        rec.record_event({"kind": "panic", "time_s": 2.0, "command_id": None, "command": None,
                          "reason": "button", "detail": {}})
        rec.record_pose("truth", 1.0, 2.0, 0.5, time_s=2.0)
    assert rec.stats.dropped == 0 and rec.stats.errors == 0

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        by_topic = {ch.topic: summary.statistics.channel_message_counts.get(ch.id, 0)
                    for ch in summary.channels.values()}
        schema_names = {summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        assert by_topic["/can/rx"] == 3000
        assert by_topic["/can/tx"] == 500
        assert by_topic["/events"] == 1
        assert by_topic["/pose/truth"] == 1
        assert by_topic["/tf"] == 2  # world->site at start, rover_truth in site
        assert {"foxglove.Log", "foxglove.PoseInFrame", "foxglove.FrameTransform", "vstb.can"} <= schema_names
        assert len(summary.chunk_indexes) > 5  # 4 KiB chunks: many small chunks, not one big one

        frames = []
        for _schema, channel, message in reader.iter_messages(topics=["/can/rx", "/events"]):
            if channel.topic == "/can/rx":
                frames.append(schemas.unpack_can(message.data))
            else:
                log = json.loads(message.data)
                assert log["level"] == 4 and log["message"].startswith("panic")
                assert log["event"]["reason"] == "button"
    assert frames[7].arbitration_id == 0x101 and frames[7].data == bytes([7] * 8)


def test_a_full_queue_drops_and_counts_instead_of_blocking(tmp_path):
    rec = Recorder(tmp_path / "small.mcap", queue_max=4)
    offered = 20000
    accepted = sum(rec.record_can("rx", 0x10, b"\x01\x02") for _ in range(offered))
    stats = rec.close()
    assert accepted == stats.enqueued
    assert stats.enqueued + stats.dropped == offered
    assert stats.written == stats.enqueued
    with open(tmp_path / "small.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    # the world->site transform written at start is the one record not counted by the queue
    assert summary.statistics.message_count == stats.written + 1


def test_bad_topic_and_direction_are_named(tmp_path):
    with Recorder(tmp_path / "x.mcap") as rec:
        for call, expected in ((lambda: rec.record("/nope", {}), "unknown MCAP topic '/nope'"),
                               (lambda: rec.record_can("up", 1, b""), "'rx' or 'tx'")):
            try:
                call()
            except ValueError as exc:
                assert expected in str(exc)
            else:
                raise AssertionError(f"expected ValueError containing {expected!r}")


def test_unserialisable_record_is_counted_and_skipped(tmp_path):
    path = tmp_path / "e.mcap"
    with Recorder(path) as rec:
        rec.record("/telemetry", {"bad": object()})
        rec.record("/telemetry", {"time_s": 1.0})
    assert rec.stats.errors == 1 and rec.stats.written == 1
    with open(path, "rb") as f:
        msgs = [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=["/telemetry"])]
    assert msgs == [{"time_s": 1.0}]


def test_can_record_round_trip_and_rejections():
    blob = schemas.pack_can(0x7FF, b"\xaa\xbb\xcc", flags=schemas.CAN_FLAG_REMOTE)
    assert len(blob) == 14
    rec = schemas.unpack_can(blob)
    assert (rec.arbitration_id, rec.dlc, rec.data, rec.flags) == (0x7FF, 3, b"\xaa\xbb\xcc", 2)
    for bad, needle in ((b"\x00" * 13, "13 bytes"), (schemas.CAN_RECORD.pack(1, 0, 9, bytes(8)), "dlc 9")):
        try:
            schemas.unpack_can(bad)
        except ValueError as exc:
            assert needle in str(exc)
        else:
            raise AssertionError("expected ValueError")


def test_quaternion_heading_round_trip():
    for heading in (-3.0, -1.0, 0.0, 0.7, 3.1):
        assert abs(schemas.yaw_of(schemas.quaternion(0.0, 0.0, heading)) - heading) < 1e-12


def test_an_encoded_payload_is_written_as_is_and_the_log_says_its_format(tmp_path):
    """The gateway encodes a tick's telemetry once (encode_json) and the recorder writes those bytes."""
    import pytest

    from logs.errors import LogError
    from logs.recorder import LOG_FORMAT, encode_json

    telemetry = {"tick": 3, "pose": {"x": 1.5, "y": -0.25, "heading": 0.1}, "faults": {"stall"}}
    payload = encode_json(telemetry)
    assert json.loads(payload) == {**telemetry, "faults": ["stall"]}
    rec = Recorder(tmp_path / "run.mcap", metadata={"clock": "lockstep"})
    assert rec.record_encoded("/telemetry", payload)
    with pytest.raises(LogError, match="/can/rx"):
        rec.record_encoded("/can/rx", payload)
    with pytest.raises(LogError, match="must be bytes"):
        rec.record_encoded("/telemetry", "text")  # type: ignore[arg-type]
    rec.close()
    with open(tmp_path / "run.mcap", "rb") as f:
        reader = make_reader(f)
        messages = [m.data for _s, _c, m in reader.iter_messages(topics=["/telemetry"])]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert messages == [payload]
    assert metadata["run"] == {"log_format": LOG_FORMAT, "clock": "lockstep"} and LOG_FORMAT == "2"


def test_a_nan_is_recorded_as_null_so_strict_json_readers_keep_the_message(tmp_path):
    """The json module wrote NaN, which JSON has not (JavaScript's JSON.parse, and Foxglove, reject the
    whole message); the recorder writes null, and keys that are not strings as strings."""
    path = tmp_path / "nan.mcap"
    with Recorder(path) as rec:
        rec.record("/telemetry", {"time_s": 1.0, "pose": {"x": float("nan"), "y": float("inf")},
                                  "ids": {3: "a"}})
    assert rec.stats.errors == 0
    with open(path, "rb") as f:
        (data,) = [bytes(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=["/telemetry"])]
    assert json.loads(data, parse_constant=lambda c: pytest.fail(f"{c} in {data!r}")) == \
        {"time_s": 1.0, "pose": {"x": None, "y": None}, "ids": {"3": "a"}}


def test_a_request_with_an_integer_beyond_64_bits_is_still_recorded(tmp_path):
    """A bad command request may carry any JSON integer; the gateway rejects it, and its /commands record
    (what was asked) must be kept: orjson refuses the integer, so it is written as its decimal text."""
    path = tmp_path / "big.mcap"
    request = {"kind": "request", "command": "ARC", "args": {"arc_length_m": 2**70, "list": [-(2**64), 7]},
               "reply": {"status": "rejected"}}
    with Recorder(path) as rec:
        rec.record("/commands", request)
    assert rec.stats.errors == 0
    with open(path, "rb") as f:
        (data,) = [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=["/commands"])]
    assert data["args"] == {"arc_length_m": str(2**70), "list": [str(-(2**64)), 7]}
    assert data["reply"] == {"status": "rejected"}


def test_a_dataclass_is_recorded_as_its_fields_nested_ones_too(tmp_path):
    from dataclasses import asdict

    from firmware_model.interface import ImuSample, Obstacle

    sample = ImuSample(1.5, (0.1, -0.2, 0.3), (0.0, 0.1, 9.81), roll_rad=0.01, pitch_rad=-0.02)
    message = {"sample": sample, "seen": [Obstacle(x_m=1.0, y_m=-2.0, radius_m=0.25)], "raw": b"\x01\xff"}
    path = tmp_path / "run.mcap"
    with Recorder(path) as rec:
        rec.record("/imu", sample)
        rec.record("/telemetry", message)
    assert rec.stats.errors == 0
    with open(path, "rb") as f:
        got = {ch.topic: json.loads(m.data) for _s, ch, m in make_reader(f).iter_messages()
               if ch.topic in ("/imu", "/telemetry")}
    assert got["/imu"] == json.loads(json.dumps(asdict(sample)))
    assert got["/telemetry"] == {"sample": got["/imu"], "seen": [{"x_m": 1.0, "y_m": -2.0, "radius_m": 0.25}],
                                 "raw": "01ff"}


def _messages_in_live_file(path) -> list[bytes]:
    """The message payloads a reader of the still-open file finds (complete records only)."""
    records = StreamReader(io.BytesIO(path.read_bytes()), skip_magic=False, emit_chunks=False).records
    found: list[bytes] = []
    try:
        for record in records:
            if isinstance(record, Message):
                found.append(bytes(record.data))
    # the live file ends mid-record or without a footer, or in the chunk being written (its length is
    # filled in when it is done), or between that chunk's two last writes (its length in, its header still
    # 2**64 - 1, logs.review.chunk_header_filled_in: OverflowError): the next read finds it whole
    except (EndOfFile, RecordLengthLimitExceeded, OverflowError):
        pass
    return found


def test_flush_soon_puts_what_was_queued_into_the_live_file_before_the_interval(tmp_path):
    """A verdict ends a test: the gateway asks for it to be in the file at once, so a reader of the live
    log (a Monte Carlo worker bringing a failed run's log back) need not wait out the flush interval."""
    path = tmp_path / "live.mcap"
    verdict = {"test": "T3.4", "passed": False}

    def verdicts_in_file() -> list[dict]:
        return [m for m in map(json.loads, _messages_in_live_file(path)) if m.get("test") == "T3.4"]

    recorder = Recorder(path, flush_interval_s=60.0)
    try:
        recorder.record("/verdicts", verdict)
        time.sleep(0.2)
        assert verdicts_in_file() == [], "written before the interval without being asked"
        recorder.flush_soon()
        deadline = time.monotonic() + 5.0
        while not verdicts_in_file() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert verdicts_in_file() == [verdict]
    finally:
        recorder.close()


def test_the_writer_thread_runs_at_lower_priority_than_the_thread_that_records(tmp_path):
    """The log is throughput work: on a busy CPU the tick that records goes first (WRITER_NICE)."""
    own = thread_nice()
    assert own is not None
    recorder = Recorder(tmp_path / "nice.mcap")
    try:
        deadline = time.monotonic() + 5.0  # the writer lowers its priority as it starts
        while thread_nice(recorder._thread.native_id) == own and time.monotonic() < deadline:
            time.sleep(0.01)
        assert thread_nice(recorder._thread.native_id) == min(MAX_NICE, own + WRITER_NICE)
        assert thread_nice() == own
    finally:
        recorder.close()
