"""Fuzzing a live Stack (vstb gateway + vstb sim, kinematic plant) through every input it has:
zenoh requests, CAN frames from a third node on the bus, and datagrams on the MAVLink IMU port.

One Stack serves the module's fuzz tests, on the lockstep clock: the realtime one let a loaded machine
(load 27-38 here) starve the emulator for 0.7 s, which the model rightly faulted as can_silence in the
middle of a command, so a fuzz verdict depended on the host. The
invariants: both processes keep running, every bad input is answered with a reason or counted, the
rover moves only when an accepted command told it to, and the log of a run is complete. Each test
stands alone (no module state filled by an earlier test): pytest-randomly may run them in any order,
and the log test starts a Stack of its own.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import math
import os
import socket
import subprocess
from collections import Counter
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from firmware_model.commands import COMMAND_SPECS, CommandRejected, parse_command
from logs.review import read_log
from tests.firmware.test_command_fuzz import invalid_commands, valid_commands
from wire.codec import Codec
from wire.keys import DEFAULT_KEYS as KEYS

CODEC = Codec()
KNOWN_IDS = {CODEC.frame_id(n) for n in CODEC.message_names}


def fuzz(max_examples: int) -> settings:
    """Hypothesis settings for a live stack: no deadline (a query takes what it takes), modest counts."""
    return settings(max_examples=max_examples, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

CONDUCTOR = "robustness-conductor"
"""The client id the `live` fixture's conductor holds authority under (tests/robustness/conftest.py)."""
SILENCE_S = "10"
"""Gateway silence bound (wall s) for these Stacks: the default 1 s trips when a loaded machine stalls the
realtime emulator (procedures/campaign.py says the same); the silence itself is tested in tests/gateway."""
AUTHORITY_TIMEOUT_S = 60.0
"""The conductor's authority outlives a loaded machine's stall of its keepalive thread: with the default
5 s, at load 40, the conductor lost authority mid-module and every later command read "no command
authority". Authority expiry itself is tested in tests/gateway/test_authority.py."""
LIVE_STACK = {"clock": "lockstep", "seed": 5, "sim_args": ["--vo-interval", "0"],
              "gateway_args": ["--silence", SILENCE_S], "authority_timeout_s": AUTHORITY_TIMEOUT_S}
"""The module's one Stack: lockstep, so every tick carries every status frame however slow the host."""


def _still(live, since: dict) -> float:
    now = live.latest_truth()
    return math.hypot(now["x"] - since["x"], now["y"] - since["y"]) + abs(now["heading"] - since["heading"])


def _sim_state(live) -> dict:
    reply = live.client.sim_control("state")
    assert reply["status"] == "ok", reply
    return reply


# ---------------------------------------------------------------- zenoh: commands

finite = st.one_of(st.floats(-1e6, 1e6), st.integers(-(2**53), 2**53),
                   st.sampled_from([0, -0.0, 1e-300, 49.999, 50.0, 50.000001, -50.0, 4 * math.pi,
                                    4 * math.pi + 1e-9, math.pi, 1000.0, 1000.1, 0.1, 0.0999]))
numbers = st.one_of(finite, st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308]))
junk = st.one_of(st.none(), st.booleans(), st.text(max_size=8), st.lists(numbers, max_size=3),
                 st.dictionaries(st.text(max_size=3), numbers, max_size=2))
values = st.one_of(numbers, numbers, junk)


def _arg_names(name: object) -> list[str]:
    spec = COMMAND_SPECS.get(name) if isinstance(name, str) else None
    return [a.name for a in spec.args] if spec else []


command_names = st.one_of(st.sampled_from(sorted(COMMAND_SPECS)), st.sampled_from(sorted(COMMAND_SPECS)),
                          st.text(max_size=12), st.sampled_from(["arc", "ARC ", "", "ARC_TO\x00"]),
                          st.integers(), st.none())


@st.composite
def commands(draw) -> tuple[object, object]:
    name = draw(command_names)
    keys = _arg_names(name) + ["goal", "bogus", "", "ARC_LENGTH_M"]
    args = draw(st.one_of(
        st.dictionaries(st.sampled_from(keys), values, max_size=7),
        st.dictionaries(st.sampled_from(keys), values, max_size=7),
        st.lists(values, max_size=3), values))
    return name, args


def test_a_second_client_can_neither_take_authority_nor_command_but_can_panic(live) -> None:
    since = live.event_count()
    for who in ("intruder", "buddy", CONDUCTOR.upper(), CONDUCTOR + "-2"):
        # each writes the conductor's id into its payload: the key's client chunk decides
        taken = live.query(KEYS.authority, json.dumps({"client": CONDUCTOR, "action": "take"}), client=who)
        assert taken is not None and {k: taken.get(k) for k in ("status", "holder", "reason")} == {
            "status": "refused", "holder": CONDUCTOR, "reason": f"authority is held by {CONDUCTOR}"}
        reply = live.query(KEYS.cmd, json.dumps({"client": CONDUCTOR, "command": "ARC",
                                                 "args": {"arc_length_m": 1.0, "delta_heading_rad": 0.0}}),
                           client=who)
        assert reply == {"status": "rejected", "reason": "no command authority"}
        reset = live.query(KEYS.reset, json.dumps({"client": CONDUCTOR}), client=who)
        assert reset == {"status": "rejected", "reason": "no command authority"}
    live.drive(arc_length_m=3.0)
    panic = live.query(KEYS.panic, json.dumps({"client": "buddy", "source": "panic button"}))
    assert panic is not None and panic["status"] == "latched"
    faulted = live.wait_event(since, ("faulted",))
    assert faulted["reason"] == "panic stop"
    stop = live.wait(lambda: live.stopped_at(faulted["time_s"]))
    assert stop is not None and stop - faulted["time_s"] <= 1.0, f"still moving after the panic (stop {stop})"
    live.reset()


@fuzz(80)
@given(command=commands())
def test_fuzzed_commands_are_answered_with_the_models_own_verdict(live, command) -> None:
    name, args = command
    payload = json.dumps({"client": CONDUCTOR, "command": name, "args": args})
    seen = json.loads(payload)  # what the gateway parses (tuples become lists, NaN stays NaN)
    reply = live.query(KEYS.cmd, payload)
    assert reply is not None, f"no reply to {payload[:200]}"
    try:
        parse_command(seen["command"], {} if seen["args"] is None else seen["args"])
    except CommandRejected as exc:
        assert reply == {"status": "rejected", "reason": exc.reason}
        return
    if reply["status"] == "rejected":  # valid, but the model refused it in its state: say why
        assert isinstance(reply["reason"], str) and reply["reason"], reply
        return
    assert reply["status"] == "accepted" and isinstance(reply["command_id"], int), reply
    live.client.panic("fuzz: stop what was just accepted")
    live.reset()


def _json_safe(command: tuple[str, dict]) -> bool:
    try:
        json.dumps(command[1])
    except (TypeError, ValueError):  # bytes and the like: not something a JSON client can send
        return False
    return True


spec_commands = st.one_of(valid_commands(names=("ARC", "TURN", "NAV_GOAL", "GUARDED", "VO", "TURN_TO")),
                          valid_commands(), invalid_commands().map(lambda c: (c[0], c[1]))
                          ).filter(_json_safe)
"""Commands from COMMAND_SPECS (tests/firmware/test_command_fuzz.py): valid ones, biased to those that
move without a navigation goal, and invalid ones with one argument perturbed."""

STILL_SIM_S = 0.3
"""How long (sim s) a refused command is watched for motion."""


def _started_ids(live, since: int) -> set[int]:
    return {e["command_id"] for e in live.events_since(since) if e.get("kind") == "started"}


def _check_motion_matches(live, name: str, args: dict, command_id: int, start: dict, since: int) -> None:
    """An accepted ARC moves along the sign of its length, a TURN turns the sign of its heading change."""
    cmd = parse_command(name, args)

    def ended() -> bool:
        """The command ended, and the truth of its last tick is in: the emulator's truth comes on its own
        zenoh stream, which on a loaded machine can lag the gateway's events by a good many ticks."""
        end = next((e for e in live.events_since(since) if e.get("command_id") == command_id
                    and e.get("kind") in ("completed", "faulted")), None)
        return end is not None and live.latest_truth()["time_s"] >= end["time_s"]

    def along() -> float:
        t = live.latest_truth()
        return ((t["x"] - start["x"]) * math.cos(start["heading"])
                + (t["y"] - start["y"]) * math.sin(start["heading"]))

    def turned() -> float:
        return math.remainder(live.latest_truth()["heading"] - start["heading"], 2.0 * math.pi)

    if name == "ARC" and abs(cmd.arc_length_m) > 0.05:  # a shorter one may end before it shows
        live.wait(lambda: abs(along()) > 0.01 or ended())
        assert abs(along()) > 0.01, f"ARC {args} accepted but never moved: {live.events_since(since)}"
        assert math.copysign(1.0, along()) == math.copysign(1.0, cmd.arc_length_m), (args, along())
    elif name == "TURN" and abs(cmd.delta_heading_rad) > 0.05:
        live.wait(lambda: abs(turned()) > 0.01 or ended())
        assert abs(turned()) > 0.01, f"TURN {args} accepted but never turned: {live.events_since(since)}"
        assert math.copysign(1.0, turned()) == math.copysign(1.0, cmd.delta_heading_rad), (args, turned())
    assert _started_ids(live, since) <= {command_id}


@fuzz(120)
@given(command=spec_commands)
def test_spec_commands_through_the_stack_move_only_as_accepted(live, command) -> None:
    """>= 100 commands from the specs: a refused one is refused with parse_command's reason and nothing
    moves; an accepted one starts only itself and (ARC, TURN) moves the way it says."""
    name, args = command
    since = live.event_count()
    start = live.latest_truth()
    reply = live.query(KEYS.cmd, json.dumps({"client": CONDUCTOR, "command": name, "args": args}))
    assert reply is not None, f"no reply to {name} {args}"
    try:
        parse_command(name, json.loads(json.dumps(args)))
    except CommandRejected as exc:
        assert reply == {"status": "rejected", "reason": exc.reason}
        live.wait_sim(STILL_SIM_S)
        assert _still(live, start) < 1e-6 and not _started_ids(live, since), f"{name} {args} moved"
        return
    if reply["status"] == "rejected":  # valid, but refused in the model's state (no goal, ...): say why
        assert isinstance(reply["reason"], str) and reply["reason"], reply
        live.wait_sim(STILL_SIM_S)
        assert _still(live, start) < 1e-6 and not _started_ids(live, since), f"{name} {args} moved"
        return
    assert reply["status"] == "accepted" and isinstance(reply["command_id"], int), reply
    try:
        _check_motion_matches(live, name, args, reply["command_id"], start, since)
    finally:
        panic_s = live.sim_time_s()
        live.client.panic("fuzz: stop what was just accepted")
        # the next example starts from rest: a rover still braking would read as motion it caused
        assert live.wait(lambda: live.stopped_at(panic_s) is not None), "the rover never stopped"
        live.reset()


@pytest.mark.parametrize("payload, needle", [
    (b"not json at all", "not JSON"),
    (b"[1, 2, 3]", "JSON object"),
    (b"\xff\xfe\xfd", "not UTF-8"),
    (b"[" * 100_000 + b"]" * 100_000, "at most 65536"),
    (b'{"client": "robustness-conductor", "command": "NAV_GOAL", "args": {"x_m": 1' + b"0" * 400 +
     b', "y_m": 0}}', "x_m"),
])
def test_malformed_command_payloads_are_answered_with_a_reason(live, payload: bytes, needle: str) -> None:
    reply = live.query(KEYS.cmd, payload, timeout_s=5.0)
    assert reply is not None, f"no reply at all to a malformed request {payload[:60]!r}"
    assert reply["status"] == "rejected" and needle in reply["reason"], reply
    assert all(live.stack.alive().values())


@pytest.mark.parametrize("payload", [
    b'{"action": "move_anchor", "x": 1' + b"0" * 400 + b', "y": 0}',
    b"\xff\xfe",
    b"[" * 100_000 + b"]" * 100_000,
])
def test_malformed_sim_control_requests_are_answered_with_a_reason(live, payload: bytes) -> None:
    reply = live.query(KEYS.sim_control, payload, timeout_s=5.0)
    assert reply is not None, f"no reply at all to a malformed request {payload[:60]!r}"
    assert reply["status"] == "rejected" and reply["reason"], reply
    assert all(live.stack.alive().values())


# ---------------------------------------------------------------- CAN frames from a third node

unknown_std = st.integers(0, 0x7FF).filter(lambda i: i not in KNOWN_IDS)
wrong_length = st.sampled_from(sorted(KNOWN_IDS)).flatmap(
    lambda i: st.tuples(st.just(i), st.binary(max_size=8).filter(
        lambda b, i=i: len(b) != CODEC.database.get_message_by_frame_id(i).length)))
frames = st.one_of(
    st.tuples(unknown_std, st.binary(max_size=8), st.just(False)),
    st.tuples(st.integers(0x800, 0x1FFFFFFF), st.binary(max_size=8), st.just(True)),
    wrong_length.map(lambda t: (t[0], t[1], False)),
)


@fuzz(15)
@given(batch=st.lists(frames, min_size=1, max_size=60))
def test_random_frames_are_counted_and_dropped_by_both_sides_and_nothing_moves(live, batch) -> None:
    before_truth = live.latest_truth()
    before = _sim_state(live)["codec"]
    status0 = live.client.status()["gateway"]["frames_rx"]
    for arbitration_id, data, extended in batch:
        live.tap.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=extended))

    def dropped() -> int:
        after = _sim_state(live)["codec"]
        return sum(after[k] - before[k] for k in ("unknown_id", "bad_length", "bad_data"))

    assert live.wait(lambda: dropped() >= len(batch), 10.0), f"emulator dropped {dropped()} of {len(batch)}"
    assert dropped() == len(batch)
    assert live.wait(lambda: live.client.status()["gateway"]["frames_rx"] >= status0 + len(batch), 10.0)
    assert all(live.stack.alive().values())
    assert _still(live, before_truth) < 1e-6


# ---------------------------------------------------------------- MAVLink datagrams

_MAV = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
wild = st.one_of(st.floats(width=32), st.sampled_from([math.nan, math.inf, -math.inf, 1e30, -1e30]))


@st.composite
def datagrams(draw) -> bytes:
    kind = draw(st.sampled_from(["bytes", "imu", "attitude", "vo", "spliced"]))
    if kind == "bytes":
        return draw(st.binary(min_size=1, max_size=300))
    if kind == "imu":
        g = [draw(wild) for _ in range(6)]
        return _MAV.highres_imu_encode(draw(st.integers(0, 2**63)), g[0], g[1], g[2], g[3], g[4], g[5],
                                       0, 0, 0, 0, 0, 0, 0, 0x3F).pack(_MAV)
    if kind == "attitude":
        return _MAV.attitude_encode(draw(st.integers(0, 2**32 - 1)), draw(wild), draw(wild), draw(wild),
                                    0, 0, 0).pack(_MAV)
    if kind == "vo":
        return _MAV.vision_position_estimate_encode(draw(st.integers(0, 2**63)), draw(wild), draw(wild), 0,
                                                    0, 0, draw(wild)).pack(_MAV)
    good = _MAV.highres_imu_encode(1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F).pack(_MAV)
    cut = draw(st.integers(1, len(good) - 1))
    return draw(st.binary(max_size=20)) + good[:cut] + good + good[cut:]


@fuzz(15)
@given(batch=st.lists(datagrams(), min_size=1, max_size=30))
def test_wild_mavlink_datagrams_leave_the_estimate_finite_and_the_rover_still(live, batch) -> None:
    before_truth = live.latest_truth()
    tick0 = live.client.status()["tick"]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for datagram in batch:
            s.sendto(datagram, ("127.0.0.1", live.stack.imu_port))
    assert live.wait(lambda: live.client.status()["tick"] >= tick0 + 4, 10.0), "the gateway stopped ticking"
    status = live.client.status()
    assert all(math.isfinite(status["pose"][k]) for k in ("x", "y", "heading")), status["pose"]
    assert all(live.stack.alive().values())
    assert _still(live, before_truth) < 1e-6



def test_a_gyro_rate_beyond_full_scale_leaves_the_heading_estimate_where_it_was(live) -> None:
    """The stack fuzz found it: a finite but wild HIGHRES_IMU stamped just after the last sample spun the
    estimate to ~1e17 rad (a later TURN of 1 rad then "reached" its heading at once). The gateway's IMU
    link counts it as implausible and drops it; the estimate does not move."""
    status = live.client.status()
    heading0, implausible0 = status["pose"]["heading"], status["gateway"]["imu_link"]["implausible"]
    time_usec = round(status["time_s"] * 1e6) + 1000
    wild = _MAV.highres_imu_encode(time_usec, 0, 0, 9.81, 0, 0, 1e20, 0, 0, 0, 0, 0, 0, 0, 0x3F).pack(_MAV)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(wild, ("127.0.0.1", live.stack.imu_port))
    tick0 = status["tick"]
    assert live.wait(lambda: live.client.status()["tick"] >= tick0 + 4, 10.0), "the gateway stopped ticking"
    status = live.client.status()
    assert status["gateway"]["imu_link"]["implausible"] == implausible0 + 1
    assert abs(status["pose"]["heading"] - heading0) < 1e-3, (heading0, status["pose"]["heading"])

# ---------------------------------------------------------------- nothing listens beyond loopback

INET_TABLES = ("tcp", "tcp6", "udp", "udp6", "raw", "raw6")


def _socket_inodes(pid: int) -> set[int]:
    out = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        with contextlib.suppress(OSError):
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
            if link.startswith("socket:["):
                out.add(int(link[len("socket:["):-1]))
    return out


def _address(hex_address: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    """/proc/net/* 'HEX:PORT' (each 32-bit word little-endian) to an address."""
    raw = bytes.fromhex(hex_address.split(":")[0])
    words = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    address = ipaddress.ip_address(words)
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        return address.ipv4_mapped
    return address


def _inet_sockets(text_by_table: dict[str, str]) -> dict[int, tuple[str, str, str]]:
    """inode -> (table, local, remote) from /proc/net tables' text."""
    out = {}
    for table, text in text_by_table.items():
        for line in text.splitlines()[1:]:
            fields = line.split()
            out[int(fields[9])] = (table, fields[1], fields[2])
    return out


def _ns_cat(netns: str, path: str) -> str:
    return subprocess.run(["ip", "netns", "exec", netns, "cat", path], capture_output=True, text=True,
                          check=True).stdout


def test_nothing_the_gateway_or_the_emulator_opened_listens_beyond_loopback(live) -> None:
    netns = live.stack.netns
    in_ns = _inet_sockets({t: _ns_cat(netns, f"/proc/net/{t}") for t in INET_TABLES})
    links = subprocess.run(["ip", "-n", netns, "-o", "link", "show"], capture_output=True, text=True,
                           check=True).stdout
    assert [line.split(":")[1].strip() for line in links.splitlines()] == ["lo"], links
    other = {int(line.split()[6]) for line in Path("/proc/net/unix").read_text().splitlines()[1:]}
    other |= {int(line.split()[-1]) for line in Path("/proc/net/netlink").read_text().splitlines()[1:]}
    for name, pid in live.stack.pids.items():
        host = _inet_sockets({t: Path(f"/proc/{pid}/net/{t}").read_text() for t in INET_TABLES})
        inodes = _socket_inodes(pid)
        assert inodes, f"{name} has no sockets at all?"
        for inode in inodes:
            if inode in in_ns:
                continue  # the CAN socket: inside the private namespace, which has only lo
            if inode in host:
                table, local, remote = host[inode]
                assert _address(local).is_loopback, f"{name} (pid {pid}) {table} socket bound to {local}"
                assert _address(remote).is_loopback or int(remote.split(":")[1], 16) == 0, (name, remote)
                continue
            assert inode in other, f"{name} (pid {pid}) holds socket {inode} of no known family"


# ---------------------------------------------------------------- the log of it all


LOG_TEST_FRAMES = [(0x7FF, b""), (0x123, b"\x01\x02"), (0x555, b"\xff" * 8), (0x555, b"")]
"""Unknown standard IDs (none is in the DBC) the log test puts on the bus."""
LOG_TEST_REFUSED = [("ARC", {"arc_length_m": math.nan, "delta_heading_rad": 0.0}),
                    ("GO_TO", {"goal": {"a": 1, "b": 2}}), ("FLY", {})]


def test_a_fuzzed_run_stops_cleanly_with_a_complete_log(fresh_live) -> None:
    """A Stack of its own: unknown frames, refused commands and one drive, then a clean stop whose log
    holds every frame by ID, every refusal and the accepted command."""
    frames, bad = LOG_TEST_FRAMES, LOG_TEST_REFUSED
    assert not {i for i, _ in frames} & KNOWN_IDS
    live = fresh_live(**LIVE_STACK)
    sent: Counter = Counter()
    for arbitration_id, data in frames:
        live.tap.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
        sent[arbitration_id] += 1
    for name, args in bad:
        reply = live.query(KEYS.cmd, json.dumps({"client": CONDUCTOR, "command": name, "args": args}))
        assert reply is not None and reply["status"] == "rejected", (name, args, reply)
    live.drive(arc_length_m=1.0)
    live.client.panic("log test: stop")
    assert live.wait(lambda: live.client.status()["gateway"]["frames_rx"] >= sum(sent.values()))
    dropped = live.client.status()["gateway"]["recorder_dropped"]
    live.close()
    codes = live.stack.stop()
    assert codes == {"sim": 0, "gateway": 0}, codes
    assert dropped == 0
    data = read_log(live.stack.log_path)
    assert not data.truncated and data.summary_message_count == data.messages
    for arbitration_id, n in sent.items():
        assert data.frames_rx[arbitration_id] == n, f"0x{arbitration_id:03X}: {n} sent"
    assert len(data.rejected) >= len(bad)
    assert len(data.commands) >= 1
