"""End to end: `vstb sim --plant kinematic` and `vstb gateway` as processes over udp_multicast in a
private namespace, driven over zenoh like a test conductor; a listener on the bus sees what the wire carried.

Every wait here is bounded in wall time only to fail instead of hanging; nothing asserts a speed.
"""

from __future__ import annotations

import json
import math
import signal
import threading
from collections import Counter

import pytest

from gateway.stack import Stack, wait_for
from logs.review import review
from wire.codec import DRIVE_STATUS, FAULT_BIT, Codec, frame_id
from wire.keys import DEFAULT_KEYS as KEYS
from wire.netns import PrivateNamespace, namespaces_supported
from wire.transport import open_bus
from wire.zenoh_config import open_session

pytestmark = [pytest.mark.netns,
              pytest.mark.skipif(not namespaces_supported()[0], reason=namespaces_supported()[1])]

codec = Codec()
DRIVE_STATUS_IDS = {frame_id(name) for name in DRIVE_STATUS.values()}
SYNC_KEY = f"0x{frame_id('SYNC'):03X}"
LATCHED, DEADMAN = FAULT_BIT["estop_latched"], FAULT_BIT["deadman"]
WAIT_S = 120.0


class BusWatch:
    """Counts every frame per ID and keeps the latest decoded DRIVE_STATUS of each wheel."""

    def __init__(self, spec: str) -> None:
        self.bus = open_bus(spec)
        self.counts: Counter = Counter()
        self.drive: dict[int, dict] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _take(self, msg) -> None:
        self.counts[msg.arbitration_id] += 1
        if msg.arbitration_id in DRIVE_STATUS_IDS:
            d = codec.decode(msg)
            if d is not None:
                self.drive[msg.arbitration_id] = d.signals

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is not None:
                self._take(msg)

    def all_wheels(self, predicate) -> bool:
        return len(self.drive) == 6 and all(predicate(s) for s in self.drive.values())

    def close(self) -> Counter:
        """Stop and drain (idempotent): the counts include frames still in the socket."""
        if self._stop.is_set():
            return self.counts
        self._stop.set()
        self._thread.join()
        while (msg := self.bus.recv(timeout=0.3)) is not None:
            self._take(msg)
        self.bus.shutdown()
        return self.counts


class Conductor:
    """A zenoh client of the gateway: queries, and the latest telemetry, truth and events."""

    def __init__(self, port: int, client: str = "tc") -> None:
        self.client = client
        self.session = open_session(connect_port=port)
        self.events: list[dict] = []
        self.truth: dict | None = None
        self.telemetry: dict | None = None
        self._subs = [
            self.session.declare_subscriber(KEYS.events, lambda s: self.events.append(self._json(s))),
            self.session.declare_subscriber(KEYS.truth,
                                            lambda s: setattr(self, "truth", self._json(s))),
            self.session.declare_subscriber(KEYS.telemetry,
                                            lambda s: setattr(self, "telemetry", self._json(s))),
        ]

    @staticmethod
    def _json(sample) -> dict:
        return json.loads(sample.payload.to_string())

    def ask(self, key: str, **request) -> dict:
        request.setdefault("client", self.client)
        if key in KEYS.client_keys:  # these name their requester in the key
            key = KEYS.for_client(key, self.client)
        for reply in self.session.get(key, payload=json.dumps(request), timeout=10.0):
            assert reply.ok is not None, reply.err.payload.to_string()
            return json.loads(reply.ok.payload.to_string())
        raise AssertionError(f"no reply on {key}")

    def command(self, name: str, **args) -> dict:
        return self.ask(KEYS.cmd, command=name, args=args)

    def outcome(self, command_id: int) -> dict:
        """Wait for the command's completed or faulted event."""
        def done():
            return next((e for e in self.events if e["command_id"] == command_id
                         and e["kind"] in ("completed", "faulted")), None)
        assert wait_for(lambda: done() is not None, WAIT_S), f"no outcome for command {command_id}"
        return done()

    def close(self) -> None:
        if self.session.is_closed():
            return
        for sub in self._subs:
            sub.undeclare()
        self.session.close()


@pytest.fixture
def rig(tmp_path):
    """A namespace, a bus watch started before either process, the stack, and a conductor with authority."""
    with PrivateNamespace() as ns:
        spec = f"udp_multicast:239.74.163.2@{ns.name}"
        watch = BusWatch(spec)
        try:
            # --silence 10 and a 60 s authority: the defaults (1 s, 5 s of wall) trip when a loaded machine
            # stalls the emulator or this conductor; silence and expiry have tests of their own
            with Stack(netns=ns.name, plant="kinematic", seed=3, run_dir=tmp_path,
                       sim_args=["--vo-interval", "0"], gateway_args=["--silence", "10"],
                       authority_timeout_s=60.0) as stack:
                tc = Conductor(stack.zenoh_port)
                try:
                    assert tc.ask(KEYS.authority, action="take")["status"] == "granted"
                    yield stack, tc, watch
                finally:
                    tc.close()
        finally:
            watch.close()


def test_arc_to_a_goal_ends_pointing_at_it(rig):
    stack, tc, _watch = rig
    goal = (4.0, 3.0)
    assert tc.command("NAV_GOAL", x_m=goal[0], y_m=goal[1])["status"] == "accepted"
    reply = tc.command("ARC_TO", arc_length_m=1.5, waydisc_m=0.5)
    assert reply["status"] == "accepted", reply
    done = tc.outcome(reply["command_id"])
    assert done["kind"] == "completed", done
    assert wait_for(lambda: tc.truth is not None and tc.truth["time_s"] >= done["time_s"], 10.0)
    t = tc.truth
    bearing = math.atan2(goal[1] - t["y"], goal[0] - t["x"])
    error = math.remainder(bearing - t["heading"], 2 * math.pi)
    assert abs(error) < math.radians(3.0), f"ends {math.degrees(error):.2f} deg off the goal; truth {t}"
    assert math.hypot(t["x"], t["y"]) > 1.0  # it drove the arc rather than turning in place


def test_an_invalid_command_is_rejected_with_the_reason_and_nothing_moves(rig):
    stack, tc, watch = rig
    reply = tc.command("ARC", arc_length_m=1.0e4, delta_heading_rad=0.0)  # beyond the arc length limit
    assert reply["status"] == "rejected" and "arc_length_m" in reply["reason"], reply
    start_tick = tc.telemetry["tick"] if tc.telemetry else 0
    assert wait_for(lambda: tc.telemetry is not None and tc.telemetry["tick"] >= start_tick + 40, WAIT_S)
    assert tc.truth is not None and math.hypot(tc.truth["x"], tc.truth["y"]) < 1e-6
    assert watch.all_wheels(lambda s: s["RATE"] == 0.0)


def test_a_second_client_without_authority_is_refused(rig):
    stack, tc, _watch = rig
    other = Conductor(stack.zenoh_port, client="intruder")
    try:
        assert other.ask(KEYS.authority, action="take")["status"] == "refused"
        assert other.command("TURN", delta_heading_rad=0.2) == {"status": "rejected",
                                                                "reason": "no command authority"}
        assert other.ask(KEYS.panic, source="test buddy")["status"] == "latched"  # anyone may panic
    finally:
        other.close()


def test_a_panic_mid_drive_zeroes_every_wheel_and_latches(rig):
    stack, tc, watch = rig
    reply = tc.command("ARC", arc_length_m=2.0, delta_heading_rad=0.0)
    assert reply["status"] == "accepted"
    assert wait_for(lambda: tc.truth is not None and tc.truth["x"] > 0.1, WAIT_S)
    assert watch.all_wheels(lambda s: abs(s["RATE"]) > 0.05)
    assert tc.ask(KEYS.panic, source="panic button")["status"] == "latched"
    assert tc.outcome(reply["command_id"])["kind"] == "faulted"
    assert wait_for(lambda: watch.all_wheels(lambda s: s["RATE"] == 0.0 and s["FAULT"] & LATCHED), WAIT_S)
    # the truth stream may lag the bus: take the stop position once truth itself holds still for 8 ticks
    # (reading it at once gave a sample 1.3 mm before the stop at load 40)
    x_stop = None

    def truth_still() -> bool:
        nonlocal x_stop
        before = dict(tc.truth)
        if not wait_for(lambda: tc.truth["tick"] >= before["tick"] + 8, WAIT_S):
            return False
        x_stop = tc.truth["x"]
        return abs(x_stop - before["x"]) < 1e-6

    assert wait_for(truth_still, WAIT_S), "the rover never stood still after the panic"
    again = tc.command("ARC", arc_length_m=0.5, delta_heading_rad=0.0)
    assert again["status"] == "rejected" and "panic" in again["reason"]
    tick = tc.telemetry["tick"]
    assert wait_for(lambda: tc.telemetry["tick"] >= tick + 16, WAIT_S)
    assert tc.truth["x"] == pytest.approx(x_stop, abs=1e-3) and tc.telemetry["estop"] is True
    assert watch.counts[frame_id("ESTOP")] >= 1


def test_the_mcap_holds_every_frame_the_bus_carried(rig, tmp_path):
    stack, tc, watch = rig
    reply = tc.command("ARC", arc_length_m=0.2, delta_heading_rad=0.0)
    assert tc.outcome(reply["command_id"])["kind"] == "completed"
    tick = tc.telemetry["tick"]
    assert wait_for(lambda: tc.telemetry["tick"] >= tick + 8, WAIT_S)  # wheels at rest, counters settled
    wear = tc.telemetry["wear"]
    tc.close()
    codes = stack.stop()  # emulator first, then the gateway (SIGINT: the MCAP gets its summary)
    assert codes["gateway"] == 0
    counts = watch.close()
    report = review(stack.log_path)
    assert report["truncated"] is False
    assert report["frames_by_id"] == {f"0x{i:03X}": n for i, n in sorted(counts.items())}
    assert report["frames_by_id"][SYNC_KEY] > 20
    assert [c["status"] for c in report["commands"]] == ["completed"]
    assert report["distance_m"] == pytest.approx(0.2, abs=0.01)
    # the review's rotation from the logged encoder frames agrees with the model's own wear counters
    assert report["wheel_deg"] == pytest.approx(wear["wheel_deg"], abs=0.5)
    assert report["steer_deg"] == pytest.approx(wear["steer_deg"], abs=0.5)
    assert report["wheel_deg"] == pytest.approx(6 * math.degrees(0.2 / 0.25), rel=0.05)


def test_a_gateway_killed_with_sigkill_leaves_a_readable_log_and_the_motors_stop_on_their_deadman(rig):
    stack, tc, watch = rig
    reply = tc.command("ARC", arc_length_m=3.0, delta_heading_rad=0.0)
    assert reply["status"] == "accepted"
    assert wait_for(lambda: tc.truth is not None and tc.truth["x"] > 0.1, WAIT_S)
    assert watch.all_wheels(lambda s: abs(s["RATE"]) > 0.05)

    seen: list[dict] = []

    def drive_on_disk() -> bool:
        """Whether the live log holds the command and some ticks of the drive: the recorder writes every
        flush interval (0.25 s) and a kill -9 loses what it had not written yet. (The file's size is no
        sign: a chunk begins with its header, 52 bytes and no message.)"""
        seen.append(review(stack.log_path))
        return bool(seen[-1]["commands"]) and seen[-1]["frames_by_id"].get(SYNC_KEY, 0) > 8

    assert wait_for(drive_on_disk, WAIT_S)
    before = seen[-1]
    assert stack.kill_gateway(signal.SIGKILL) == -signal.SIGKILL
    # nobody commands the wheels now: each drive controller stops itself on its deadman
    assert wait_for(lambda: watch.all_wheels(lambda s: s["RATE"] == 0.0 and s["FAULT"] & DEADMAN), WAIT_S)
    report = review(stack.log_path)
    assert report["truncated"] is True and report["recovered_messages"] >= before["recovered_messages"] > 100
    assert report["commands"][0]["command"] == "ARC"
    assert report["frames_by_id"][SYNC_KEY] >= before["frames_by_id"][SYNC_KEY] > 8


def test_stack_options_reach_both_processes_and_the_estimate_starts_at_the_start_pose(tmp_path):
    start = (-1.5, 2.0, -0.5)
    with Stack(plant="kinematic", run_dir=tmp_path, start_pose=start, obstacles=[(6.0, 2.0, 0.3)],
               cable_length_m=12.5, anchor=(-1.0, 2.0), sim_args=["--vo-interval", "0"]) as stack:
        tc = Conductor(stack.zenoh_port)
        try:
            assert wait_for(lambda: tc.telemetry is not None and tc.truth is not None, WAIT_S)
            pose = tc.telemetry["pose"]
            assert (pose["x"], pose["y"], pose["heading"]) == pytest.approx(start, abs=1e-3)
            assert (tc.truth["x"], tc.truth["y"], tc.truth["heading"]) == pytest.approx(start, abs=1e-3)
            assert tc.telemetry["umbilical"]["length_m"] == pytest.approx(12.5, abs=1e-3)
            assert tc.telemetry["umbilical"]["paid_out_m"] == pytest.approx(0.5, abs=1e-3)
            state = tc.ask(KEYS.sim_control, action="state")
            assert state["obstacles"] == [[6.0, 2.0, 0.3]] and state["anchor"] == [-1.0, 2.0]
        finally:
            tc.close()
