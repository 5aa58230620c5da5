"""A failed run's log from a kept stack: the tail of a live MCAP read record by complete record (a record
still being written waits for the next read), and one run's messages written as an MCAP of their own
that the project's review reads alone."""

from __future__ import annotations

import struct
import time
from pathlib import Path

from mcap.opcode import Opcode

from logs.recorder import Recorder
from logs.review import read_log
from procedures.montecarlo.logslice import LogTail, run_log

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
        first = tail.read()
        assert [m.log_time for m in first if m.log_time >= T0] == [T0 + i for i in range(40)]
        assert tail.read() == []  # nothing new
    finally:
        recorder.close()
    data = run_log(first, tail, since_ns=T0 + 10)
    out = tmp_path / "run.mcap"
    out.write_bytes(data)
    log = read_log(out)
    assert not log.truncated and log.messages == 30  # its events only, in a file with its own footer
    assert [e["i"] for e in log.events] == list(range(10, 40))


def test_a_record_still_being_written_waits_for_the_next_read(tmp_path: Path) -> None:
    whole = tmp_path / "whole.mcap"
    recorder = Recorder(whole, chunk_size=1024)
    _events(recorder, run=0, count=60)
    recorder.close()
    data = whole.read_bytes()
    live = tmp_path / "live.mcap"
    tail = LogTail(live)
    assert tail.read() == []  # not there yet
    chunks = [at for at, opcode in _records(data) if opcode == Opcode.CHUNK]
    assert len(chunks) > 3
    cut = chunks[len(chunks) // 2] + 20  # inside a chunk in the middle of the data
    live.write_bytes(data[:cut])
    first = tail.read()
    assert tail.offset <= cut and len(first) < 61
    with live.open("ab") as f:
        f.write(data[cut:])
    rest = tail.read()
    times = [m.log_time for m in first + rest if m.log_time >= T0]
    assert times == [T0 + i for i in range(60)]  # each message once, none lost at the cut
