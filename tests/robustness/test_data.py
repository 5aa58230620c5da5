"""Data: a SIGKILLed gateway loses at most about a second of log, every clean run's MCAP is closed with
its summary, and the same seed gives the same verdicts and the same decoded telemetry."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from firmware_model.geometry import CONTROL_TICK_S
from logs.review import read_log
from procedures.campaign import run_campaign
from vstb_sim.actuators import ActuatorLimits
from vstb_sim.nodes import NodeConfig
from wire.codec import DRIVE_STATUS, FAULT_BIT, Codec, frame_id

SYNC_ID = frame_id("SYNC")
HEARTBEAT_ID = frame_id("GATEWAY_HEARTBEAT")
DRIVE_STATUS_IDS = {frame_id(name) for name in DRIVE_STATUS.values()}
CODEC = Codec()
NODES = NodeConfig()
LIMITS = ActuatorLimits()
MAX_LOSS_S = 1.0
"""The log may miss at most this much (wall) before a kill -9: its chunks are flushed every 0.25 s."""
DETERMINISM_TEST = "T3.4/front-right"
"""One ARC_TO test of the default matrix (a goal to the front right, waydisc)."""
CLOCK_FIELDS = ("time_s", "tick", "held")
"""Telemetry fields about the testbed clock, not the rover: `held` says whether the paced gateway was
holding the clock when it published, which depends on when (wall) the command arrived. An unpaced
drive starts on a different tick in each run, so its tick and time differ too."""
PACED_CLOCK_FIELDS = ("held",)
"""In a paced campaign every test's run starts at tick 0 of a reset testbed: tick and time repeat."""
QUIET = ["--vo-interval", "0", "--gyro-noise", "0", "--accel-noise", "0", "--lockstep-timeout", "5"]
"""Emulator options with no gyro or accelerometer noise and no VO. The attitude noise (ImuConfig) has
no option in `vstb sim`, so the telemetry's `tilt` still differs and is left out of that comparison.
The lockstep wait is long (5 s) so a loaded machine does not make the emulator step without the gateway."""
REPEATABLE_GATEWAY = ["--silence", "10", "--imu-wait", "5"]
"""A gateway whose wall-clock waits a loaded machine does not run out: 10 s of silence, and 5 s for an
IMU packet (given up on, it would count in the next tick and the run would differ)."""


def _summary_matches(path: str | Path) -> int:
    """Check the MCAP has a summary whose statistics count every message in it; that count."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None, f"{path}: no summary"
        counted = sum(1 for _ in reader.iter_messages())
    assert summary.statistics.message_count == counted > 0, (path, summary.statistics.message_count, counted)
    return counted


def _telemetry(path: str | Path) -> list[dict]:
    with open(path, "rb") as f:
        return [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=["/telemetry"])]


def _from_start(telemetry: list[dict], command: str = "ARC_TO",
                clock_fields: tuple[str, ...] = CLOCK_FIELDS) -> list[dict]:
    """Telemetry of the ticks `command` is active (plus the one after it ended), without the clock fields."""
    def active(t: dict) -> bool:
        return (t.get("active") or {}).get("command") == command

    first = next(i for i, t in enumerate(telemetry) if active(t))
    last = next((i for i in range(first, len(telemetry)) if not active(telemetry[i])), len(telemetry) - 1)
    return [{k: v for k, v in t.items() if k not in clock_fields} for t in telemetry[first:last + 1]]


def _deadman_stop_sim_s(frames: list, killed_at: float) -> float | None:
    """Sim s from the last tick the gateway answered to the first SYNC after `killed_at` closing a burst in
    which all six DRIVE_STATUS report rate 0 with the deadman bit; None if not yet.

    The last tick answered is the one before the last GATEWAY_HEARTBEAT on the bus, wherever the tap's
    arrival clock puts it: a tap thread that lags on a loaded machine stamps heartbeats sent before the
    kill after it (one such lag of ~1.2 s wall once read as 9.6 s sim from the last command to the stop).
    Six wheels stopped on their deadman cannot happen while the gateway still commands them, so a
    snapshot that has not caught up yet cannot end the search early."""
    answered_ms = None
    rates: dict[int, tuple[float, int]] = {}
    last_sync_ms = None
    for t, msg in frames:
        i = msg.arbitration_id
        if i == HEARTBEAT_ID:
            answered_ms = last_sync_ms
        elif i in DRIVE_STATUS_IDS:
            d = CODEC.decode(msg)
            rates[i] = (d.signals["RATE"], d.signals["FAULT"])
        elif i == SYNC_ID:
            last_sync_ms = CODEC.decode(msg).signals["SIM_TIME_MS"]
            if t > killed_at and answered_ms is not None and len(rates) == 6 and all(
                    r == 0.0 and f & FAULT_BIT["deadman"] for r, f in rates.values()):
                return (last_sync_ms - answered_ms) / 1e3
            rates = {}
    return None


def test_a_gateway_killed_mid_drive_loses_under_a_second_of_log_and_the_drives_stop_on_their_deadman(
        fresh_live) -> None:
    live = fresh_live(seed=2, gateway_args=["--silence", "10"])
    live.drive(arc_length_m=4.0)
    live.wait_sim(3.0)
    time.sleep(2.0 * MAX_LOSS_S)  # more than the allowed loss of wall time on the bus and in the log
    killed_at = time.time()
    assert live.stack.kill_gateway(signal.SIGKILL) == -signal.SIGKILL
    syncs_on_bus = sum(1 for t, f in live.tap.snapshot()
                       if f.arbitration_id == SYNC_ID and t < killed_at - MAX_LOSS_S)
    data = read_log(live.stack.log_path)
    assert data.truncated
    assert data.last_log_ns is not None and data.last_log_ns / 1e9 >= killed_at - MAX_LOSS_S, \
        f"the log ends {killed_at - data.last_log_ns / 1e9:.2f} s before the kill"
    assert data.frames_rx[SYNC_ID] >= syncs_on_bus > 0, (data.frames_rx[SYNC_ID], syncs_on_bus)
    deadman_stop_s = live.wait(lambda: _deadman_stop_sim_s(live.tap.snapshot(), killed_at), 60.0)
    assert deadman_stop_s is not None, "the drives never reported a deadman stop after the gateway died"
    assert deadman_stop_s <= NODES.deadman_s + LIMITS.top_wheel_rate_rad_s / LIMITS.wheel_accel_rad_s2 \
        + 2 * CONTROL_TICK_S, f"{deadman_stop_s:.3f} s (sim) from the last command to six stopped wheels"
    review = subprocess.run([sys.executable, "-m", "vstb.cli", "review", "--json", str(live.stack.log_path)],
                            capture_output=True, text=True, timeout=120)
    assert review.returncode == 0, review.stderr
    report = json.loads(review.stdout)
    assert report["truncated"] is True and report["commands"][0]["command"] == "ARC"
    assert report["frames_by_id"][f"0x{SYNC_ID:03X}"] == data.frames_rx[SYNC_ID]


def test_the_same_seed_gives_the_same_verdicts_and_the_same_decoded_telemetry(tmp_path) -> None:
    runs = [run_campaign(None, tmp_path / f"run-{i}", plant="kinematic", seed=7, only=[DETERMINISM_TEST])
            for i in range(2)]
    for run in runs:  # clean runs: each MCAP closed with its summary
        assert [r.passed for r in run.results] == [True], run.results[0].reason
        assert all(_summary_matches(log) for log in run.logs)
    verdicts = [[(v["test"], v["passed"], v["reason"]) for v in read_log(r.logs[0]).verdicts] for r in runs]
    assert verdicts[0] == verdicts[1] == [(DETERMINISM_TEST, True, "")]
    assert runs[0].results[0].truth_pose == runs[1].results[0].truth_pose  # bit for bit
    a, b = (_from_start(_telemetry(r.logs[0]), clock_fields=PACED_CLOCK_FIELDS) for r in runs)
    differing = [i for i, (x, y) in enumerate(zip(a, b, strict=False)) if x != y]
    assert len(a) == len(b) and not differing, (
        f"{len(differing)} of {min(len(a), len(b))} telemetry messages differ between two runs of seed 7 "
        f"(lengths {len(a)}, {len(b)}), the first {differing[0] if differing else '-'} ticks after the "
        f"start (without pacing the command lands on a different tick in each run and the noise differs)")


@pytest.mark.parametrize("quiet", [QUIET])
def test_without_sensor_noise_two_unpaced_runs_agree_tick_for_tick_from_the_start_of_the_drive(
        fresh_live, quiet) -> None:
    """With nothing drawn from the seed, an unpaced drive repeats tick for tick from its start. It
    never relaxes: a late IMU packet (the gateway's wait ran out, so the packet counted in the next
    tick) or a tick the emulator stepped without the gateway fails the test, as a broken repeat."""
    outcomes, logs, late, missed = [], [], [], []
    for _ in range(2):
        live = fresh_live(seed=7, sim_args=quiet, gateway_args=REPEATABLE_GATEWAY)
        since = live.event_count()
        assert live.client.command("NAV_GOAL", {"x_m": 3.0, "y_m": 0.8}).accepted
        reply = live.client.command("ARC_TO", {"arc_length_m": 4.0, "waydisc_m": 0.5})
        assert reply.accepted, reply
        done = live.wait_event(since, ("completed", "faulted"), command_id=reply.command_id)
        assert done["kind"] == "completed", (done["reason"], done["detail"])
        live.wait_sim(1.0)
        late.append(live.client.status()["gateway"]["imu_late"])
        missed.append(live.client.sim_control("state")["stats"]["missed_ticks"])
        outcomes.append({k: v for k, v in done.items() if k != "time_s"})
        live.close()
        assert live.stack.stop() == {"sim": 0, "gateway": 0}
        _summary_matches(live.stack.log_path)
        logs.append(live.stack.log_path)
    a, b = ([{k: v for k, v in t.items() if k != "tilt"} for t in _from_start(_telemetry(p))] for p in logs)
    assert len(a) > 100 and len(b) > 100
    assert math.hypot(a[-1]["pose"]["x"], a[-1]["pose"]["y"]) > 1.0  # it drove the arc
    assert late == [0, 0] and missed == [0, 0], f"a run that cannot repeat: imu_late {late}, missed {missed}"
    differing = [i for i, (x, y) in enumerate(zip(a, b, strict=False)) if x != y]
    assert len(a) == len(b) and not differing, f"{len(differing)} ticks differ, the first {differing[:1]}"
    assert outcomes[0] == outcomes[1]


def test_a_stack_given_a_relative_run_folder_puts_the_log_where_its_log_path_says(netns_ok, tmp_path,
                                                                                  monkeypatch) -> None:
    """The campaign and the benchmarks pass relative folders (out/...); the log must be found there."""
    from gateway.stack import Stack

    monkeypatch.chdir(tmp_path)
    with Stack(start_sim=False, run_dir="relative-run") as stack:
        log_path = Path(stack.log_path)
    assert log_path.is_file(), f"{log_path} (relative to {tmp_path}) does not exist; " \
        f"found {sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob('*.mcap'))}"
    assert log_path.resolve().parent == (tmp_path / "relative-run").resolve()
