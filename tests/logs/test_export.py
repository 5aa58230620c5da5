"""`vstb review LOG --export-can FILE`: the CAN tools' formats, read back with python-can, equal the MCAP."""

from __future__ import annotations

from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from logs.export import ExportError, export_can
from logs.recorder import Recorder
from logs.schemas import CAN_FLAG_EXTENDED, unpack_can
from vstb.cli import main as vstb_main
from wire.codec import Codec

T0_NS = 1_797_000_000_123_456_789
"""A wall-clock log time (ns) of this era: float seconds keep about 0.2 us of it."""
TIME_TOL_S = 1.5e-6
"""The candump and ASC formats print microseconds; BLF keeps ns offsets from a ms start."""


def _write_run(path: Path, ticks: int = 30, chunk_size: int = 32 * 1024) -> None:
    """A scripted exchange: per tick SYNC and a DRIVE_STATUS received, a DRIVE_CMD and a heartbeat sent,
    one extended-id frame, and rx/tx pairs whose log times interleave out of file order."""
    codec = Codec()
    with Recorder(path, chunk_size=chunk_size) as rec:
        for k in range(ticks):
            t = T0_NS + k * 125_000_000
            status = codec.encode("DRIVE_STATUS_LF", {"ANGLE": 0.01 * k, "RATE": 0.1, "CURRENT": 1.0,
                                                      "FAULT": 0})
            sync = codec.encode("SYNC", {"TICK": k, "IMU_COUNT": k % 256, "SIM_TIME_MS": k * 125})
            cmd = codec.encode("DRIVE_CMD_LF", {"RATE_CMD": 0.1, "ENABLE": 1, "TICK": k})
            beat = codec.encode("GATEWAY_HEARTBEAT", {"TICK": k, "STATE": 1, "COUNTER": k % 256})
            rec.record_can("rx", status.arbitration_id, status.data, log_time_ns=t + 10_000)
            rec.record_can("rx", sync.arbitration_id, sync.data, log_time_ns=t + 20_000)
            # the tick's command is recorded before the late status frame of the rx thread
            rec.record_can("tx", cmd.arbitration_id, cmd.data, log_time_ns=t + 40_000)
            rec.record_can("rx", status.arbitration_id, status.data, log_time_ns=t + 30_000)
            rec.record_can("tx", beat.arbitration_id, beat.data, log_time_ns=t + 50_000)
        rec.record_can("rx", 0x1ABCDE01, b"\x01\x02\x03", log_time_ns=T0_NS + ticks * 125_000_000,
                       flags=CAN_FLAG_EXTENDED)
        rec.record("/telemetry", {"time_s": 0.0, "tick": 0})


def _mcap_frames(path: Path) -> list[tuple[int, bool, int, bytes, bool]]:
    """(log ns, is_rx, id, data, extended) of every raw frame, read with mcap's own reader, in log-time
    order (stable over file order)."""
    out = []
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(topics=["/can/rx", "/can/tx"]):
            rec = unpack_can(message.data)
            out.append((message.log_time, channel.topic == "/can/rx", rec.arbitration_id, rec.data,
                        bool(rec.flags & CAN_FLAG_EXTENDED)))
    return sorted(out, key=lambda frame: frame[0])


def _compare(log_messages: list[can.Message], mcap_frames: list, *, relative_time: bool) -> None:
    assert len(log_messages) == len(mcap_frames)
    t_first = mcap_frames[0][0] * 1e-9
    for i, (msg, (log_ns, is_rx, frame_id, data, extended)) in enumerate(zip(log_messages, mcap_frames,
                                                                                strict=True)):
        where = f"frame {i}"
        assert msg.arbitration_id == frame_id, where
        assert bytes(msg.data) == data, where
        assert msg.dlc == len(data), where
        assert msg.is_extended_id == extended, where
        assert msg.is_rx == is_rx, where
        expected = log_ns * 1e-9 - t_first if relative_time else log_ns * 1e-9
        assert msg.timestamp == pytest.approx(expected, abs=TIME_TOL_S), where


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_export_reads_back_frame_by_frame_equal_to_the_mcap(tmp_path: Path, suffix: str) -> None:
    log = tmp_path / "run.mcap"
    _write_run(log)
    mcap_frames = _mcap_frames(log)
    assert len(mcap_frames) == 30 * 5 + 1
    assert [f[0] for f in mcap_frames] == sorted(f[0] for f in mcap_frames)

    out = tmp_path / f"run{suffix}"
    result = export_can(log, out)
    assert (result.frames, result.rx, result.tx, result.truncated) == (151, 91, 60, False)

    # ASC writes times relative to its first frame (the absolute start is in its header, to the ms)
    messages = list(can.LogReader(out))
    _compare(messages, mcap_frames, relative_time=suffix == ".asc")
    if suffix == ".asc":
        absolute = list(can.ASCReader(out, relative_timestamp=False))
        assert absolute[0].timestamp == pytest.approx(T0_NS * 1e-9 + 10e-6, abs=1e-3)


def test_candump_export_is_in_the_format_candump_and_canplayer_use(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    _write_run(log, ticks=1)
    export_can(log, tmp_path / "run.log")
    lines = (tmp_path / "run.log").read_text().splitlines()
    first_status = f"({(T0_NS + 10_000) * 1e-9:.6f}) vcan0 100#"
    assert lines[0].startswith(first_status) and lines[0].endswith(" R")
    assert lines[1].split()[2].startswith("010#") and lines[1].endswith(" R")  # SYNC
    # the late status frame (log time +30 us) comes before the command recorded ahead of it (+40 us)
    assert lines[2].split()[2].startswith("100#")
    assert lines[3].split()[2].startswith("020#") and lines[3].endswith(" T")  # DRIVE_CMD_LF
    assert lines[-1].split()[2] == "1ABCDE01#010203"  # extended ids are written with 8 digits


def test_export_of_a_cut_log_keeps_the_frames_of_its_complete_chunks(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    _write_run(log, ticks=400, chunk_size=1024)
    full = _mcap_frames(log)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.read_bytes()[: log.stat().st_size // 2])
    result = export_can(cut, tmp_path / "cut.blf")
    assert result.truncated
    assert 0 < result.frames < len(full)
    messages = list(can.LogReader(tmp_path / "cut.blf"))
    _compare(messages, full[: result.frames], relative_time=False)


def test_export_refuses_an_unknown_extension_and_a_missing_log(tmp_path: Path, capsys) -> None:
    log = tmp_path / "run.mcap"
    _write_run(log, ticks=2)
    assert vstb_main(["review", str(log), "--export-can", str(tmp_path / "run.txt")]) == 2
    err = capsys.readouterr().err
    assert "run.txt" in err and ".log (candump)" in err and ".asc" in err and ".blf" in err
    assert not (tmp_path / "run.txt").exists()
    with pytest.raises(ExportError, match="no such log file"):
        export_can(tmp_path / "none.mcap", tmp_path / "none.log")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all" * 10)
    assert vstb_main(["review", str(junk), "--export-can", str(tmp_path / "junk.asc")]) == 2
    assert "is not an MCAP file" in capsys.readouterr().err


def test_review_cli_exports_and_says_what_it_wrote(tmp_path: Path, capsys) -> None:
    log = tmp_path / "run.mcap"
    _write_run(log, ticks=4)
    out = tmp_path / "can" / "run.asc"
    assert vstb_main(["review", str(log), "--export-can", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"exported 21 CAN frames (rx 13, tx 8) to {out} as Vector ASC" in printed
    assert len(list(can.LogReader(out))) == 21
