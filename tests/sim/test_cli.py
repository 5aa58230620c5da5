"""`vstb sim` as a process: argument errors, readiness line, SIGTERM, injected crash; zenoh control."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time

import can
import pytest

from gateway.stack import wait_for
from vstb.cli import main
from vstb_sim.emulator import CRASH_EXIT_CODE, Emulator
from vstb_sim.kinematic import KinematicPlant
from wire.ports import free_port


def _sim_argv(*extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "vstb.cli",
        "sim",
        "--can",
        "virtual:solo",
        "--plant",
        "kinematic",
        "--imu",
        f"udp:127.0.0.1:{free_port()}",
        *extra,
    ]


@pytest.fixture
def processes():
    """Start processes; each is killed by its PID at the end, also when the test fails."""
    started: list[subprocess.Popen] = []

    def start(argv: list[str]) -> subprocess.Popen:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--terrain", "moon"], "unknown terrain 'moon'"),
        (["--terrain", "slope:35"], "slope angle must be in (0, 20]"),
        (["--fault", "drive_stall:XX@3"], "not a wheel"),
        (["--fault", "crash"], "needs a sim time"),
        (["--start", "1,2"], "--start '1,2'"),
        (["--imu", "udp:10.0.0.1:5000"], "loopback only"),
        (["--imu-rate", "3"], "IMU rate 3 Hz"),
        (["--cable-length", "0"], "umbilical length"),
        (["--start", "40,0,0"], "beyond the cable"),
    ],
)
def test_bad_arguments_exit_2_naming_the_problem(args, needle, capsys):
    argv = ["sim", "--can", "virtual:x", "--plant", "kinematic", "--imu", "udp:127.0.0.1:45999", *args]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "vstb sim: error:" in err and needle in err


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--gyro-bias", "1e300,0,0"], "--gyro-bias must be numbers in [-17.4533, 17.4533] rad/s"),
        (["--gyro-noise", "1e300"], "--gyro-noise must be a number in [0, 17.4533] rad/s"),
        (["--accel-noise", "1e300"], "--accel-noise must be a number in [0, 392.266] m/s^2"),
        (["--plant", "physics", "--physics-step", "0"], "--physics-step 0.0: physics_step_s must be in (0, "),
        (["--seed", "-1"], "--seed -1: must be an integer in 0..4294967295"),
        (["--obstacle", "1e308,0,0.5"], "--obstacle '1e308,0,0.5': 'x' must be within +-1000 m"),
        (["--fault", "crash@1e308"], "--fault 'crash@1e308': fault crash: 'at_s' must be at most"),
    ],
)
def test_values_no_run_can_use_exit_2_before_the_ready_line(args, needle, capsys):
    """These were taken: the IMU errors crashed the run at its first sample (a traceback, exit 1), a 0 s
    physics step ran with the default one, seed -1 ran though a reset refuses it. --duration bounds
    the run should one be taken again."""
    argv = ["sim", "--can", "virtual:x", "--plant", "kinematic", "--imu", "udp:127.0.0.1:45999",
            "--duration", "0.25", *args]
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert "vstb sim ready" not in out
    assert err.startswith("vstb sim: error: ") and needle in err, err


def test_a_zenoh_session_that_cannot_open_exits_1_naming_it_not_the_usage_code(capsys):
    # nothing listens on the port: a start-up failure of the run, not a bad argument (that is exit 2)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    argv = ["sim", "--can", "virtual:x", "--plant", "kinematic", "--imu", "udp:127.0.0.1:45999",
            "--zenoh", str(port)]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "vstb sim: error: cannot open zenoh session" in err and str(port) in err


def test_an_unusable_zenoh_config_file_is_a_usage_error(tmp_path, capsys):
    config = tmp_path / "bad.json5"
    config.write_text("{not json5")
    argv = ["sim", "--can", "virtual:x", "--plant", "kinematic", "--imu", "udp:127.0.0.1:45999",
            "--zenoh-config", str(config)]
    assert main(argv) == 2
    assert f"--zenoh-config {config}" in capsys.readouterr().err


def test_ready_line_then_clean_sigterm(processes):
    proc = processes(_sim_argv("--clock", "realtime"))
    ready = proc.stdout.readline()
    assert ready.startswith("vstb sim ready can=virtual:solo ")
    assert f"pid={proc.pid}" in ready
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0
    assert "vstb sim: stopped at tick" in proc.stderr.read()


def test_injected_crash_exits_abruptly(processes):
    proc = processes(_sim_argv("--clock", "realtime", "--fault", "crash@0.25"))
    assert proc.stdout.readline().startswith("vstb sim ready")
    assert proc.wait(timeout=20) == CRASH_EXIT_CODE
    err = proc.stderr.read()
    assert "injected crash" in err
    assert "stopped at tick" not in err  # no orderly shutdown


def test_duration_runs_that_much_sim_time(processes):
    proc = processes(_sim_argv("--clock", "realtime", "--duration", "0.5"))
    assert proc.wait(timeout=20) == 0
    assert "stopped at tick 4 (t=0.500 s)" in proc.stderr.read()


def test_zenoh_truth_and_control():
    from vstb_sim.zenoh_io import NOT_HOLDER, SimZenoh
    from wire.keys import DEFAULT_KEYS as KEYS
    from wire.zenoh_config import open_session

    port = free_port()
    gateway_side = open_session(listen_port=port)
    bus = can.Bus(interface="virtual", channel="vstb-sim-zenoh-test")
    emu = Emulator(KinematicPlant(), bus)
    sim = None
    truths: list[dict] = []
    try:
        sim = SimZenoh(emu, port)
        sub = gateway_side.declare_subscriber(
            KEYS.truth, lambda s: truths.append(json.loads(s.payload.to_string()))
        )

        control_key = KEYS.for_client(KEYS.sim_control, "tc")

        def ask(obj) -> dict:
            # the queryable's declaration reaches the router a moment after the session opens
            deadline = time.monotonic() + 10.0
            while True:
                replies = list(gateway_side.get(control_key, payload=json.dumps(obj), timeout=5.0))
                if replies or time.monotonic() > deadline:
                    break
                time.sleep(0.05)
            assert replies, "the emulator's vstb/sim/control queryable never answered"
            return json.loads(replies[0].ok.payload.to_string())

        not_holder = ask({"action": "move_anchor", "x": 2.0, "y": -1.0})
        assert not_holder == {"status": "rejected", "reason": NOT_HOLDER}
        # what the gateway announces when tc takes authority: now tc may change the testbed
        holder = gateway_side.declare_publisher(KEYS.holder)
        assert wait_for(lambda: holder.put(json.dumps({"holder": "tc", "valid_s": 60.0}))
                        or sim.holder.holds("tc"), 10.0)
        assert ask({"action": "move_anchor", "x": 2.0, "y": -1.0})["status"] == "ok"
        rejected = ask({"action": "move_anchor", "x": 2.0})
        assert rejected["status"] == "rejected" and "'y'" in rejected["reason"]
        replies = list(gateway_side.get(control_key, payload="not json", timeout=5.0))
        assert "not JSON" in json.loads(replies[0].ok.payload.to_string())["reason"]
        for _ in range(3):
            emu.begin_tick()
            emu.finish_tick(wall_deadline=0.0)
        state = ask({"action": "state"})
        assert state["tick"] == 2
        assert state["anchor"] == [2.0, -1.0]
        deadline = time.monotonic() + 5.0
        while (not truths or truths[-1]["tick"] < 2) and time.monotonic() < deadline:
            time.sleep(0.02)
        ticks = [t["tick"] for t in truths]
        assert len(ticks) >= 2 and ticks == list(range(ticks[0], 3))  # in order, one per tick
        assert truths[-1]["x"] == 0.0 and truths[-1]["time_s"] == 0.25
        sub.undeclare()
    finally:
        if sim is not None:
            sim.close()
        gateway_side.close()
        bus.shutdown()


@pytest.mark.netns
def test_sim_process_answers_on_udp_multicast_in_a_private_namespace(private_netns, processes):
    """The real transport: `vstb sim` in lockstep, this test as the gateway (commands, IMU link)."""
    from vstb_sim.standin.commander import Commander
    from wire.imu_link import ImuReceiver
    from wire.transport import DEFAULT_GROUP, open_bus

    spec = f"udp_multicast:{DEFAULT_GROUP}@{private_netns.name}"
    imu_port = free_port()
    imu = ImuReceiver(imu_port)
    bus = open_bus(spec)
    try:
        proc = processes(
            [
                sys.executable,
                "-m",
                "vstb.cli",
                "sim",
                "--can",
                spec,
                "--plant",
                "kinematic",
                "--imu",
                f"udp:127.0.0.1:{imu_port}",
                "--terrain",
                "flat",
            ]
        )
        assert proc.stdout.readline().startswith("vstb sim ready")
        cmd = Commander(bus)
        cmd.drive_arc(0.042, 0.0)
        ticks = []
        while len(ticks) < 40:
            tick = cmd.wait_sync(timeout_s=10.0)
            assert tick is not None, "no SYNC from the emulator"
            ticks.append(tick)
            cmd.answer(tick)
        assert ticks == list(range(ticks[0], ticks[0] + 40))  # lockstep: no tick skipped
        lf = cmd.status("DRIVE_STATUS_LF")
        assert lf["RATE"] == pytest.approx(0.168, abs=1e-3)
        assert lf["ANGLE"] > 0.168 * 0.125 * 30
        deadline = time.monotonic() + 5.0
        samples = []
        while len(samples) < 40 and time.monotonic() < deadline:
            samples += imu.poll()
            time.sleep(0.01)
        assert cmd.status("SYNC")["IMU_COUNT"] == ticks[-1] + 1
        assert len(samples) >= 40
    finally:
        bus.shutdown()
        imu.close()


@pytest.mark.parametrize(
    ("payload", "needle"),
    [
        (b'{"action": "move_anchor", "x": 1' + b"0" * 400 + b', "y": 0}', "'x' must be a finite number"),
        (b"\xff\xfe", "not UTF-8"),
        (b"[" * 100_000 + b"]" * 100_000, "at most 65536"),
        (b"[" * 20_000 + b"]" * 20_000, "nests too deeply"),
        (b"[1, 2]", "JSON object"),
    ],
)
def test_malformed_control_requests_get_a_reason(payload, needle):
    from wire.request import parse_request

    emu = Emulator(KinematicPlant(), can.Bus(interface="virtual", channel="vstb-sim-malformed"))
    try:
        reply = emu.control(parse_request(payload))
    except ValueError as exc:  # what SimZenoh turns into {"status": "rejected", "reason"}
        reply = {"status": "rejected", "reason": str(exc)}
    finally:
        emu.bus.shutdown()
    assert reply["status"] == "rejected"
    assert needle in reply["reason"]
