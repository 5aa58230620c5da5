"""A failed run's log from a kept stack: the tail of a live MCAP taken record by complete record (a record
still being written waits for the next take), and one run's records made an MCAP of their own that the
project's review reads alone: chunks of the run copied as they are, a chunk begun before it opened for
its messages of the run."""

from __future__ import annotations

import struct
import time
from pathlib import Path
from types import SimpleNamespace

from mcap.opcode import Opcode

from logs.recorder import Recorder
from logs.review import read_log
from procedures.montecarlo.logslice import LogTail, logged_since, run_log

T0 = time.time_ns() + 3600 * 10**9
"""The runs' log times: an hour ahead, after the /tf message a Recorder logs when it opens."""


def _records(data: bytes) -> list[tuple[int, int]]:
    """(offset, opcode) of every record of an MCAP file (8 bytes of magic, then opcode, length, content)."""
    out, at = [], 8
    while at + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, at)
        out.append((at, opcode))
        at += 9 + length
    return out


def _events(recorder: Recorder, run: int, count: int) -> None:
    for i in range(count):
        recorder.record_event({"kind": "accepted", "run": run, "i": i}, log_time_ns=T0 + run * 10**9 + i)


def test_each_run_gets_its_own_messages_from_the_live_file_and_its_log_reads_alone(tmp_path: Path) -> None:
    path = tmp_path / "stack.mcap"
    recorder = Recorder(path, chunk_size=1024)
    tail = LogTail(path)
    try:
        _events(recorder, run=0, count=40)
        recorder.close()  # closed here only to have every record on disk; a live file is below
        records = tail.take()
        assert tail.take() == b""  # nothing new, and the closed file's summary is not a run's
    finally:
        recorder.close()
    data = run_log(records, tail, since_ns=T0 + 10)
    out = tmp_path / "run.mcap"
    out.write_bytes(data)
    log = read_log(out)
    assert not log.truncated and log.messages == 30  # its events only, in a file with its own footer
    assert [e["i"] for e in log.events] == list(range(10, 40))
    chunks = [records[at - 8:at - 8 + 9 + struct.unpack_from("<Q", records, at - 8 + 1)[0]]
              for at, opcode in _records(b"\0" * 8 + records) if opcode == Opcode.CHUNK]  # after no magic
    assert len(chunks) > 3 and all(c[0] == Opcode.CHUNK for c in chunks)
    assert chunks[-1] in data, "a chunk wholly of the run is copied as it is"
    assert chunks[0] not in data, "a chunk begun before the run is not"


def test_a_record_still_being_written_waits_for_the_next_take(tmp_path: Path) -> None:
    whole = tmp_path / "whole.mcap"
    recorder = Recorder(whole, chunk_size=1024)
    _events(recorder, run=0, count=60)
    recorder.close()
    data = whole.read_bytes()
    live = tmp_path / "live.mcap"
    tail = LogTail(live)
    assert tail.take() == b""  # not there yet
    chunks = [at for at, opcode in _records(data) if opcode == Opcode.CHUNK]
    assert len(chunks) > 3
    cut = chunks[len(chunks) // 2] + 20  # inside a chunk in the middle of the data
    live.write_bytes(data[:cut])
    first = tail.take()
    assert tail.offset <= cut and len(first) < cut
    with live.open("ab") as f:
        f.write(data[cut:])
    rest = tail.take()
    out = tmp_path / "run.mcap"
    out.write_bytes(run_log(first + rest, tail, since_ns=T0))
    assert [e["i"] for e in read_log(out).events] == list(range(60))  # each once, none lost at the cut


def test_a_chunk_whose_header_is_not_filled_in_yet_waits_for_the_next_take(tmp_path: Path) -> None:
    """The writer finishes a chunk with two writes, its record length and then its header: read between
    them, the chunk's length is right and its header still says 2**64-1 (a Monte Carlo run once failed
    with OverflowError reading such a chunk at its start)."""
    whole = tmp_path / "whole.mcap"
    recorder = Recorder(whole, chunk_size=1024)
    _events(recorder, run=0, count=60)
    recorder.close()
    data = whole.read_bytes()
    at = [at for at, opcode in _records(data) if opcode == Opcode.CHUNK][2]
    content = at + 9
    name_length = struct.unpack_from("<I", data, content + 28)[0]
    header_end = content + 32 + name_length + 8
    unfilled = (struct.pack("<QQQII", 0, 0, 2**64 - 1, 2**32 - 1, name_length)
                + data[content + 32:content + 32 + name_length] + struct.pack("<Q", 2**64 - 1))
    live = tmp_path / "live.mcap"
    live.write_bytes(data[:content] + unfilled + data[header_end:])
    tail = LogTail(live)
    first = tail.take()
    assert tail.offset == at and len(first) == at - 8  # up to that chunk, which is left for later
    assert tail.take() == b""
    live.write_bytes(data)  # the header filled in
    rest = tail.take()
    out = tmp_path / "run.mcap"
    out.write_bytes(run_log(first + rest, tail, since_ns=T0))
    assert [e["i"] for e in read_log(out).events] == list(range(60))


def test_a_verdict_is_found_by_the_message_indexes(tmp_path: Path) -> None:
    path = tmp_path / "stack.mcap"
    recorder = Recorder(path, chunk_size=1024)
    _events(recorder, run=0, count=30)
    recorder.record("/verdicts", {"test": "T3.4", "passed": False}, log_time_ns=T0 + 500)
    _events(recorder, run=1, count=30)
    recorder.close()
    tail = LogTail(path)
    records = tail.take()
    verdicts = tail.channel_ids("/verdicts")
    assert len(verdicts) == 1
    assert logged_since(records, verdicts, T0 + 500)
    assert not logged_since(records, verdicts, T0 + 501)
    assert not logged_since(records, tail.channel_ids("/imu"), 0)  # nothing was logged there


def _flushed(recorder: Recorder, messages: int) -> None:
    """Wait (bounded) until the writer thread has written `messages` and flushed them to disk."""
    deadline = time.monotonic() + 30
    while recorder.stats.written < messages:
        assert time.monotonic() < deadline, recorder.stats
        time.sleep(0.01)
    flushes = recorder.stats.flushes
    while recorder.stats.flushes < flushes + 1:
        assert time.monotonic() < deadline, recorder.stats
        time.sleep(0.01)


def test_skip_steps_over_earlier_runs_but_keeps_their_channels(tmp_path: Path) -> None:
    path = tmp_path / "stack.mcap"
    recorder = Recorder(path, chunk_size=1024, flush_interval_s=0.05)
    tail = LogTail(path)
    try:
        _events(recorder, run=0, count=50)
        _flushed(recorder, 50)  # run 0's events (the /tf the recorder opens with is written at open)
        tail.skip()  # run 0 passed: its messages are not read, the channels (in its chunks) are kept
        assert "/events" in {c.topic for c in tail.channels.values()}
        assert tail.schemas
        _events(recorder, run=1, count=5)
    finally:
        recorder.close()
    second = tail.take()
    log_path = tmp_path / "run1.mcap"
    log_path.write_bytes(run_log(second, tail, since_ns=T0 + 10**9))
    assert [e["i"] for e in read_log(log_path).events] == list(range(5))


def test_the_wait_for_a_verdict_sees_the_verdicts_channel_that_came_with_it(tmp_path: Path,
                                                                            monkeypatch) -> None:
    """A channel is in the log from its first message on: on a fresh stack, the /verdicts channel comes
    with the first run's verdict, after the wait for it began. The wait ends at that verdict, not at its
    wall bound."""
    from procedures.montecarlo import runs

    path = tmp_path / "stack.mcap"
    recorder = Recorder(path, chunk_size=1024, flush_interval_s=0.05)
    tail = LogTail(path)
    polls: list[int] = []

    def sleep(_s: float) -> None:
        polls.append(1)
        if len(polls) == 1:  # the run ends while the worker waits: its verdict, the log's first
            recorder.record("/verdicts", {"test": "T3.4", "passed": False}, log_time_ns=T0 + 500)
            recorder.flush_soon()
            _flushed(recorder, 31)
        time.sleep(0.001)

    try:
        _events(recorder, run=0, count=30)
        _flushed(recorder, 30)
        assert tail.take() and not tail.channel_ids("/verdicts")
        monkeypatch.setattr(runs, "LOG_FLUSH_WAIT_S", 60.0)
        monkeypatch.setattr(runs, "time", SimpleNamespace(monotonic=time.monotonic, sleep=sleep))
        records = runs._records_until_verdict(tail, T0)
    finally:
        recorder.close()
    assert len(polls) <= 3, f"{len(polls)} polls after the verdict was in the file"
    assert logged_since(records, tail.channel_ids("/verdicts"), T0 + 500)


def test_a_channel_defined_in_a_chunk_not_opened_is_found_by_reading_the_file_again(tmp_path: Path) -> None:
    """A take opens only chunks whose message indexes name a channel it does not know. A writer may put a
    channel's definition in a chunk of other channels' messages and its first message in the next: the
    take that meets the message reads the file again from its start for the definition, and the run's
    log reads alone with it."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    path = tmp_path / "live.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=1 << 20)
        writer.start(profile="", library="test")
        schema = writer.register_schema("Note", "jsonschema", b"{}")
        known = writer.register_channel("/known", "json", schema)
        tail = LogTail(path)

        def put(channel: int, count: int, t0: int, chunks: int = 1) -> bytes:
            for c in range(chunks):
                for i in range(count):
                    t = t0 + 10 * c + i
                    writer.add_message(channel, log_time=t, data=b'{"i": %d}' % i, publish_time=t)
                writer.flush()
            stream.flush()
            return tail.take()

        put(known, 5, T0)
        assert {c.topic for c in tail.channels.values()} == {"/known"}
        late = writer.register_channel("/late", "json", schema)  # in the next chunk, with /known's messages
        put(known, 5, T0 + 100, chunks=2)  # a take's last chunk is opened (its indexes may be still to come)
        assert tail.rescans == 0 and late not in tail.channels  # the chunk with the definition was not
        records = put(late, 3, T0 + 200)
        writer.finish()
    assert tail.rescans == 1 and tail.channels[late].topic == "/late"
    log = tmp_path / "run.mcap"
    log.write_bytes(run_log(records, tail, since_ns=T0 + 200))
    with open(log, "rb") as f:
        seen = [(channel.topic, message.data) for _, channel, message in make_reader(f).iter_messages()]
    assert seen == [("/late", b'{"i": %d}' % i) for i in range(3)]
