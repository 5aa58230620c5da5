"""The whole stack on a real SocketCAN bus (vcan0), checked with the CAN tools.

`make test-vcan` runs these inside a kernel that has SocketCAN (ci/vcan_vm.sh); elsewhere they are
skipped. A short campaign whose tests put every frame type of wire/vstb.dbc on the bus runs with
`--can socketcan:vcan0` while `candump -L vcan0` records; every recorded frame must decode against the
DBC (read with python-can's log reader, decoded with cantools), and its count per id must equal the
gateway's MCAPs (rx + tx: candump starts before the first stack, so nothing precedes it). Then a run's
MCAP is exported with `vstb review --export-can` and `canplayer` replays the candump log onto vcan0.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import can
import cantools
import pytest
from mcap.reader import make_reader

from logs.schemas import unpack_can
from wire.transport import vcan0_present

REPO = Path(__file__).resolve().parents[2]
DBC = REPO / "wire" / "vstb.dbc"
CAMPAIGN_TESTS = ("T3.3/front-right", "T4.4/front-right", "S6.1/panic mid-drive", "T3.1/drive stall mid-arc")
"""ARC_TO and ARC_UNTIL_TO to a goal, a panic stop (ESTOP, then ESTOP_RESET) and an injected fault."""
CAMPAIGN_TIMEOUT_S = 900
RCVBUF_BYTES = 8 << 20
"""Receive buffer of the recording sockets (candump -r, the replay listener): the guest has one CPU,
shared with the whole stack."""
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
REPLAY_FRAMES = 2000
"""Frames of the exported log replayed by canplayer (timestamps kept, gaps over 1 s skipped)."""

pytestmark = [
    pytest.mark.socketcan,
    pytest.mark.timeout(CAMPAIGN_TIMEOUT_S + 300),
    pytest.mark.skipif(not vcan0_present(), reason="no vcan0 (the kernel has no SocketCAN): make test-vcan "
                       "runs these in a VM"),
    pytest.mark.skipif(shutil.which("candump") is None or shutil.which("canplayer") is None,
                       reason="can-utils (candump, canplayer) not installed"),
]


@dataclass
class CampaignRun:
    out: Path
    returncode: int
    output: str
    candump_log: Path
    logs: list[Path]


def _raw_receivers() -> int:
    """CAN_RAW sockets bound on vcan0 (the kernel's receive lists)."""
    text = Path("/proc/net/can/rcvlist_all").read_text()
    return sum(1 for line in text.splitlines() if line.split()[:1] == ["vcan0"])


def _start_candump(path: Path) -> subprocess.Popen:
    """`candump -L vcan0 > path`, returned once its socket is on vcan0's receive list."""
    before = _raw_receivers()
    with open(path, "wb") as out:
        proc = subprocess.Popen(["candump", "-L", "-r", str(RCVBUF_BYTES), "vcan0"], stdout=out,
                                stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60.0
    while _raw_receivers() <= before:
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"candump did not start: {proc.communicate()[1].decode(errors='replace')}")
        time.sleep(0.05)
    return proc


def _stop_candump(proc: subprocess.Popen) -> None:
    """Stop candump once it has read everything the bus carried, i.e. it sleeps in select() (with a frame
    queued it would be runnable): SIGINT by PID (it flushes its log and exits), SIGKILL if it does not."""
    stat = Path(f"/proc/{proc.pid}/stat")
    deadline = time.monotonic() + 60.0
    asleep = 0
    while asleep < 3 and time.monotonic() < deadline and proc.poll() is None:
        state = stat.read_text().rsplit(")", 1)[1].split()[0]
        asleep = asleep + 1 if state == "S" else 0
        time.sleep(0.1)
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _replay(log: Path) -> list[tuple[int, bytes]]:
    """`canplayer -I log` onto vcan0 (timestamps kept, gaps over 1 s skipped); the (id, data) of every
    frame a SocketCAN socket opened before it heard, until the player ended and the bus went quiet."""
    heard = []
    with can.Bus(interface="socketcan", channel="vcan0") as bus:
        bus.socket.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, RCVBUF_BYTES)
        player = subprocess.Popen(["canplayer", "-I", str(log), "-s", "1", "vcan0=vcan0"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            deadline = time.monotonic() + 600.0
            while time.monotonic() < deadline:
                msg = bus.recv(timeout=2.0)
                if msg is not None:
                    heard.append((msg.arbitration_id, bytes(msg.data)))
                elif player.poll() is not None:
                    break
            assert player.wait(timeout=60) == 0, player.stderr.read().decode(errors="replace")
        finally:
            if player.poll() is None:
                player.kill()
                player.wait()
            player.stderr.close()
    return heard


def _vstb(*args: str, timeout_s: float) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vstb.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout_s)


def _summary(run: CampaignRun, key: str, value) -> None:
    """Keep a measured number in interop.json beside the run (make test-vcan prints it)."""
    path = run.out / "interop.json"
    data = json.loads(path.read_text()) if path.exists() else {}
    data[key] = value
    path.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")


@pytest.fixture(scope="module")
def campaign_run(tmp_path_factory: pytest.TempPathFactory) -> CampaignRun:
    out = Path(os.environ.get("VSTB_VCAN_OUT") or tmp_path_factory.mktemp("vcan"))
    candump_log = out / "candump.log"
    candump = _start_candump(candump_log)
    started = time.monotonic()
    try:
        result = subprocess.run(
            [sys.executable, "-m", "vstb.cli", "campaign", "--plant", "kinematic", "--can", "socketcan:vcan0",
             "--jobs", "1", "--out", str(out / "campaign"), "--only", *CAMPAIGN_TESTS],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=CAMPAIGN_TIMEOUT_S,
        )
    finally:
        _stop_candump(candump)
    (out / "campaign.txt").write_text(result.stdout)
    run = CampaignRun(out, result.returncode, result.stdout, candump_log,
                      sorted((out / "campaign" / "logs").glob("*.mcap")))
    _summary(run, "campaign_wall_s", round(time.monotonic() - started, 1))
    return run


def _mcap_counts(logs: list[Path]) -> Counter:
    """Frames per id in the gateways' MCAPs, received and sent."""
    counts: Counter = Counter()
    for log in logs:
        with open(log, "rb") as f:
            for _schema, _channel, message in make_reader(f).iter_messages(topics=["/can/rx", "/can/tx"]):
                counts[unpack_can(message.data).arbitration_id] += 1
    return counts


def test_campaign_passes_over_socketcan(campaign_run: CampaignRun) -> None:
    assert campaign_run.returncode == 0, campaign_run.output[-4000:]
    report = json.loads((campaign_run.out / "campaign" / "report.json").read_text())
    assert report["summary"]["total"] == len(CAMPAIGN_TESTS)
    assert report["summary"]["passed"] == len(CAMPAIGN_TESTS)
    ready_lines = [line for path in (campaign_run.out / "campaign" / "runs").glob("*/gateway.stdout.log")
                   for line in path.read_text().splitlines() if line.startswith("vstb gateway ready")]
    assert ready_lines and all(" can=socketcan:vcan0 " in line for line in ready_lines)
    assert len(campaign_run.logs) == len(ready_lines)


def test_every_recorded_frame_decodes_against_the_dbc(campaign_run: CampaignRun) -> None:
    db = cantools.database.load_file(str(DBC))
    names: Counter = Counter()
    unknown: Counter = Counter()
    bad_length: Counter = Counter()
    undecodable = 0
    for msg in can.LogReader(campaign_run.candump_log):
        try:
            message = db.get_message_by_frame_id(msg.arbitration_id)
        except KeyError:
            unknown[msg.arbitration_id] += 1
            continue
        if len(msg.data) != message.length:
            bad_length[message.name] += 1
            continue
        try:
            message.decode(bytes(msg.data))
        except Exception:  # cantools raises several types for data it cannot decode
            undecodable += 1
            continue
        names[message.name] += 1
    total = sum(names.values()) + sum(unknown.values()) + sum(bad_length.values()) + undecodable
    _summary(campaign_run, "candump_frames", total)
    _summary(campaign_run, "candump_unknown_ids", sum(unknown.values()))
    _summary(campaign_run, "candump_bad_lengths", sum(bad_length.values()))
    assert total > 10_000
    assert not unknown and not bad_length and undecodable == 0
    assert set(names) == {m.name for m in db.messages}, "the campaign should put every frame type on the bus"


def test_candump_counts_per_id_equal_the_gateway_mcap(campaign_run: CampaignRun) -> None:
    assert campaign_run.logs, "the campaign wrote no MCAP"
    recorded = Counter(msg.arbitration_id for msg in can.LogReader(campaign_run.candump_log))
    logged = _mcap_counts(campaign_run.logs)
    differences = {f"0x{i:03X}": recorded[i] - logged[i] for i in sorted(set(recorded) | set(logged))
                   if recorded[i] != logged[i]}
    _summary(campaign_run, "mcap_frames", sum(logged.values()))
    _summary(campaign_run, "ids", len(logged))
    _summary(campaign_run, "candump_minus_mcap_by_id", differences)
    assert differences == {}
    assert sum(recorded.values()) == sum(logged.values())


def test_exported_log_replays_onto_vcan0_with_canplayer(campaign_run: CampaignRun) -> None:
    log = max(campaign_run.logs, key=lambda p: p.stat().st_size)
    frames = sum(_mcap_counts([log]).values())
    exported = campaign_run.out / "export.log"
    done = _vstb("review", str(log), "--export-can", str(exported), timeout_s=600)
    assert done.returncode == 0, done.stderr
    assert f"exported {frames} CAN frames" in done.stdout
    for suffix in (".asc", ".blf"):
        other = _vstb("review", str(log), "--export-can", str(exported.with_suffix(suffix)), timeout_s=600)
        assert other.returncode == 0, other.stderr
        assert sum(1 for _ in can.LogReader(exported.with_suffix(suffix))) == frames

    lines = [line for line in exported.read_text().splitlines() if line.startswith("(")]
    assert len(lines) == frames
    replay = campaign_run.out / "replay-in.log"
    replay.write_text("\n".join(lines[:REPLAY_FRAMES]) + "\n")
    sent = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(replay)]

    heard = _replay(replay)
    _summary(campaign_run, "replayed_frames", len(heard))
    assert len(heard) == REPLAY_FRAMES
    assert heard == sent
    assert re.fullmatch(r"\(\d+\.\d{6}\) vcan0 [0-9A-F]{3}#[0-9A-F]* [RT]", lines[0])
