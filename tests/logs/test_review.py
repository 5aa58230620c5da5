"""`vstb review`: metrics computed from the encoder frames, commands with outcomes, truncation recovery."""

from __future__ import annotations

import json
import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from firmware_model.geometry import STEERED, WHEELS
from logs.recorder import Recorder
from logs.review import PoseSample, count_steer, read_log, review, wheel_tracks
from vstb.cli import main as vstb_main
from wire.codec import (
    COUNTER_MODULO,
    DRIVE_ANGLE_SPAN_RAD,
    FAULT_BIT,
    GATEWAY_STATE,
    IMU_COUNT_MODULO,
    STEER_WEAR_BACKLASH_RAD,
    Codec,
    frame_id,
    wrap_drive_angle,
)

REPO = Path(__file__).resolve().parents[2]


def _key(name: str) -> str:
    """The review's frames_by_id key of message `name`."""
    return f"0x{frame_id(name):03X}"


def _drive_status(codec: Codec, wheel: str, angle_rad: float):
    return codec.encode(f"DRIVE_STATUS_{wheel}", {"ANGLE": wrap_drive_angle(angle_rad), "RATE": 0.1,
                                                 "CURRENT": 1.0, "FAULT": 0})


def _steer_status(codec: Codec, corner: str, angle_rad: float, fault: int = 0):
    return codec.encode(f"STEER_STATUS_{corner}", {"ANGLE": angle_rad, "RATE": 0.0, "CURRENT": 0.5,
                                                  "FAULT": fault})


def _write_run(path: Path, start_angle_rad: float = 0.0) -> None:
    """A scripted run: 1 turn of every wheel, steer 0 -> 0.5 -> 0 rad on every corner, one command."""
    codec = Codec()
    with Recorder(path) as rec:
        t0 = 1_700_000_000_000_000_000
        n = 40
        for k in range(n + 1):
            t = t0 + k * 125_000_000
            sync = codec.encode("SYNC", {"TICK": k, "IMU_COUNT": k % IMU_COUNT_MODULO,
                                         "SIM_TIME_MS": k * 125})
            for wheel in WHEELS:
                frame = _drive_status(codec, wheel, start_angle_rad + 2 * math.pi * k / n)
                rec.record_can("rx", frame.arbitration_id, frame.data, log_time_ns=t)
            steer = 0.5 * math.sin(math.pi * k / n)  # 0 -> 0.5 -> 0: 1.0 rad of travel
            for corner in STEERED:
                stalled = k == 30 and corner == "LF"
                frame = _steer_status(codec, corner, steer, fault=FAULT_BIT["stall"] if stalled else 0)
                rec.record_can("rx", frame.arbitration_id, frame.data, log_time_ns=t)
            umb = codec.encode("UMBILICAL_STATUS", {"PAID_OUT": 3.0 + k * 0.05, "LENGTH": 30.0,
                                                    "TENSION": 5.0, "TAUT": 0})
            rec.record_can("rx", umb.arbitration_id, umb.data, log_time_ns=t)
            rec.record_can("rx", sync.arbitration_id, sync.data, log_time_ns=t)
            hb = codec.encode("GATEWAY_HEARTBEAT", {"TICK": k, "STATE": GATEWAY_STATE["driving"],
                                                    "COUNTER": k % COUNTER_MODULO})
            rec.record_can("tx", hb.arbitration_id, hb.data, log_time_ns=t)
            rec.record_pose("truth", 0.05 * k, 0.0, 0.0, time_s=k * 0.125, log_time_ns=t)
            rec.record_pose("estimate", 0.05 * k + 0.01, 0.0, 0.0, time_s=k * 0.125, log_time_ns=t)
            rec.record("/telemetry", {"time_s": k * 0.125, "tick": k, "goal": [5.0, 0.0]}, log_time_ns=t)
        rec.record("/commands", {"kind": "request", "client": "tc", "command": "ARC_TO",
                                 "args": {"arc_length_m": 2.0},
                                 "reply": {"status": "accepted", "command_id": 1}},
                   log_time_ns=t0)
        rec.record("/commands", {"kind": "request", "client": "other", "command": "ARC",
                                 "args": {},
                                 "reply": {"status": "rejected", "reason": "no command authority"}},
                   log_time_ns=t0)
        rec.record("/commands", {"kind": "completed", "command_id": 1, "command": "ARC_TO",
                                 "reason": "arc length reached", "time_s": 5.0}, log_time_ns=t0 + 1)
        rec.record_event({"kind": "panic", "time_s": 4.0, "command_id": None, "command": None,
                          "reason": "test buddy", "detail": {}}, log_time_ns=t0 + 2)
        rec.record("/verdicts", {"test": "T1", "passed": True, "reason": ""}, log_time_ns=t0 + 3)


def test_review_computes_rotation_from_encoder_frames_and_lists_outcomes(tmp_path):
    log = tmp_path / "run.mcap"
    _write_run(log)
    r = review(log)
    assert r["truncated"] is False
    assert r["wheel_deg"] == pytest.approx(6 * 360.0, abs=0.05)
    # each corner goes 0 -> 0.5 -> 0 rad; the count takes up the backlash at the start and at the turn
    assert r["steer_deg"] == pytest.approx(4 * math.degrees(1.0 - 3 * STEER_WEAR_BACKLASH_RAD), abs=0.01)
    assert r["steer_raw_deg"] == pytest.approx(4 * math.degrees(1.0), abs=0.05)
    assert r["duration_s"] == pytest.approx(5.0)
    assert r["distance_m"] == pytest.approx(2.0, abs=1e-9) and r["distance_source"] == "truth"
    assert r["umbilical_max_m"] == pytest.approx(5.0, abs=1e-3)
    assert r["panic_stops"] == 1
    assert r["frames_by_id"][_key("SYNC")] == 41 and r["frame_names"][_key("SYNC")] == "SYNC"
    assert r["frames_by_id"][_key("DRIVE_STATUS_LF")] == 41
    assert r["frames_by_id"][_key("GATEWAY_HEARTBEAT")] == 41
    statuses = [(c["command"], c["status"], c["reason"]) for c in r["commands"]]
    assert statuses == [("ARC_TO", "completed", "arc length reached"),
                        ("ARC", "rejected", "no command authority")]
    stall = [f for f in r["faults"] if f["source"] == "STEER_STATUS_LF" and f["reason"] == "stall"]
    assert len(stall) == 1 and stall[0]["time_s"] == pytest.approx(30 * 0.125)  # the tick its SYNC closes
    assert r["final"]["estimate_error_m"] == pytest.approx(0.01, abs=1e-6)
    assert r["final"]["goal"] == [5.0, 0.0]
    assert r["verdicts"] == [{"test": "T1", "passed": True, "reason": ""}]


def test_wheel_rotation_survives_the_32_bit_encoder_wrap(tmp_path):
    log = tmp_path / "wrap.mcap"
    _write_run(log, start_angle_rad=DRIVE_ANGLE_SPAN_RAD / 2 - math.pi)  # crosses the wire wrap mid-run
    assert review(log)["wheel_deg"] == pytest.approx(6 * 360.0, abs=0.05)


def test_truncated_log_recovers_complete_chunks_and_says_what_was_lost(tmp_path):
    log = tmp_path / "run.mcap"
    _write_run(log)
    whole = read_log(log)
    cut = tmp_path / "cut.mcap"
    data = log.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    r = review(cut)
    assert r["truncated"] is True
    assert 0 < r["recovered_messages"] < whole.messages
    assert r["lost_bytes"] > 0 and r["lost_bytes"] == cut.stat().st_size - read_log(cut).read_bytes


def test_a_killed_writer_leaves_a_readable_log(tmp_path):
    log = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import os, signal, time
        from logs.recorder import Recorder
        rec = Recorder({str(log)!r}, flush_interval_s=0.05)
        for i in range(5000):
            rec.record_can("rx", 0x100 + i % 6, bytes(8))
        while rec.stats.written < 5000 or rec.stats.flushes < 2:
            time.sleep(0.01)
        time.sleep(0.1)  # one more flush interval
        rec.record_can("rx", 0x7FF, bytes(8))  # still in memory when the process dies
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.returncode == -signal.SIGKILL
    r = review(log)
    assert r["truncated"] is True
    assert r["frames_rx"] == 5000  # every flushed frame recovered; the last one was never written



def test_a_log_cut_inside_the_chunk_being_written_says_so(tmp_path):
    """The recorder's writer streams the chunk it builds into the file, its length 2**64 - 1 until it is
    done; a log killed then ends with that chunk. The review keeps everything before it and names it."""
    whole = tmp_path / "whole.mcap"
    _write_run(whole)
    data = whole.read_bytes()
    data_end = data.rindex(bytes([0x0F]) + (4).to_bytes(8, "little"))  # DataEnd: opcode, length 4 (its CRC)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:data_end] + bytes([0x06]) + (2**64 - 1).to_bytes(8, "little") + bytes(40))
    full, r = review(whole), review(cut)
    assert r["truncated"] is True and r["recovered_messages"] == full["recovered_messages"]
    assert r["tail_error"].startswith("a chunk still being written when the log was cut, at byte ")

def test_a_log_cut_while_a_chunks_header_was_being_filled_in_says_so(tmp_path):
    """The writer finishes a chunk with two writes, its record length and then its header: a log killed
    between them ends with a chunk of the right length whose header still says 2**64 - 1."""
    whole = tmp_path / "whole.mcap"
    _write_run(whole)
    data = whole.read_bytes()
    at, chunks = 8, []
    while at + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, at)
        if opcode == 0x06:
            chunks.append(at)
        at += 9 + length
    last = chunks[-1]
    name_length = struct.unpack_from("<I", data, last + 9 + 28)[0]
    unfilled = struct.pack("<QQQII", 0, 0, 2**64 - 1, 2**32 - 1, name_length) \
        + data[last + 9 + 32:last + 9 + 32 + name_length] + struct.pack("<Q", 2**64 - 1)
    cut = tmp_path / "cut.mcap"
    length = struct.unpack_from("<Q", data, last + 1)[0]
    cut.write_bytes(data[:last + 9] + unfilled + data[last + 9 + len(unfilled):last + 9 + length])
    r = review(cut)
    assert r["truncated"] is True and r["recovered_messages"] > 0
    assert r["tail_error"] == f"a chunk whose header was being filled in when the log was cut, at byte {last}"


def test_review_cli_json_and_plots(tmp_path, capsys):
    log = tmp_path / "run.mcap"
    _write_run(log)
    assert vstb_main(["review", str(log), "--json", "--plot", str(tmp_path / "plots")]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("wheel_deg", "steer_deg", "distance_m", "duration_s", "commands", "faults", "panic_stops",
                "frames_by_id", "truncated", "recovered_messages"):
        assert key in out
    for name in ("tracks.png", "heading_steer.png"):
        png = (tmp_path / "plots" / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_review_cli_names_a_missing_or_foreign_file(tmp_path, capsys):
    assert vstb_main(["review", str(tmp_path / "none.mcap")]) == 2
    assert "no such log file" in capsys.readouterr().err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all" * 10)
    assert vstb_main(["review", str(junk)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("make", "expected"),
    [
        (lambda p: p.write_bytes(b""), "is empty (0 bytes): not an MCAP log"),
        (lambda p: p.mkdir(), "is a directory, not an MCAP log file"),
        (lambda p: p.write_bytes(b"\x89MCAP"), "is not an MCAP file"),  # shorter than the magic
        (lambda p: p.write_bytes(b"PK\x03\x04" + bytes(100)), "is not an MCAP file"),
    ],
    ids=["empty", "directory", "short", "zip"],
)
def test_review_cli_exits_2_for_an_empty_file_a_directory_or_another_format(tmp_path, capsys, make, expected):
    target = tmp_path / "run.mcap"
    make(target)
    assert vstb_main(["review", str(target)]) == 2
    err = capsys.readouterr().err
    assert f"vstb review: error: {target} {expected}" in err
    assert vstb_main(["review", str(target), "--export-can", str(tmp_path / "frames.asc")]) == 2
    assert expected in capsys.readouterr().err


@pytest.mark.parametrize(
    ("option", "target", "says"),
    [
        ("--plot", "FILE", "--plot {tmp}/FILE: is a file, not a folder"),
        ("--plot", "FILE/plots", "--plot {tmp}/FILE/plots: {tmp}/FILE is a file, not a folder"),
        ("--export-can", "FILE/c.log", "--export-can {tmp}/FILE/c.log: {tmp}/FILE is a file, not a folder"),
        ("--export-can", "DIR", "--export-can {tmp}/DIR: is a folder, not a file"),
        ("--export-tlog", "FILE/t.tlog",
         "--export-tlog {tmp}/FILE/t.tlog: {tmp}/FILE is a file, not a folder"),
        ("--foxglove", "FILE/v.mcap", "--foxglove {tmp}/FILE/v.mcap: {tmp}/FILE is a file, not a folder"),
    ],
)
def test_review_cli_refuses_an_output_path_it_cannot_write_naming_the_option(tmp_path, capsys, option, target,
                                                                               says):
    log = tmp_path / "run.mcap"
    _write_run(log)
    (tmp_path / "FILE").write_text("a file, not a folder\n")
    (tmp_path / "DIR").mkdir()
    assert vstb_main(["review", str(log), option, str(tmp_path / target)]) == 2
    assert capsys.readouterr().err == f"vstb review: error: {says.format(tmp=tmp_path)}\n"


def test_wheel_tracks_follow_the_rover_geometry():
    tracks = wheel_tracks([PoseSample(0.0, 1.0, 2.0, math.pi / 2)])
    # heading +90 deg (east): the left-front wheel (x 1.184, y -1.063) is at north +1.063, east +1.184
    x, y = tracks["LF"][0]
    assert x == pytest.approx(1.0 + 1.063) and y == pytest.approx(2.0 + 1.184)


def test_steer_counted_through_the_backlash_ignores_dither_and_counts_moves():
    """A reading that dithers by one count about a held angle is not rotation; a move counts all but the
    backlash it takes up."""
    scale = STEER_WEAR_BACKLASH_RAD / 1.5  # one count of STEER_STATUS.ANGLE
    counted, total = 0.2, 0.0
    for k in range(200):  # held at 0.2 rad, the encoder toggling between two counts
        moved, counted = count_steer(counted, 0.2 + scale * (k % 2))
        total += moved
    assert total == 0.0
    for k in range(1, 101):  # a real move of 0.1 rad
        moved, counted = count_steer(counted, 0.2 + 0.001 * k)
        total += moved
    assert total == pytest.approx(0.1 - STEER_WEAR_BACKLASH_RAD, abs=1e-12)
