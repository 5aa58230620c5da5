"""Determinism by construction: every campaign test starts from the emulator's defined start state and
runs on the conductor's paced clock, so its run does not depend on wall time, on --jobs, or on what
ran before it on that stack.

In process: an emulator reset gives back the run it started with, tick for tick. Live: the same seed
with --jobs 1 twice, and --jobs 1 against --jobs 2, give bit-identical truth, decoded telemetry and
events for every test (command ids aside: they count the commands the gateway took, across tests).
"""

from __future__ import annotations

import itertools
import json
import time
from collections import defaultdict
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from firmware_model import geometry
from firmware_model.config import ModelConfig
from firmware_model.executive import MobilityModel
from firmware_model.interface import DriveStatus, Sensors, SteerStatus
from gateway.stack import Stack
from procedures.api import Conductor
from procedures.campaign import run_campaign
from procedures.session import GATEWAY_ARGS, SIM_ARGS
from vstb_sim.emulator import Emulator, EmulatorConfig
from vstb_sim.errors import SimInputError
from vstb_sim.faults import FaultSchedule, parse_fault
from vstb_sim.kinematic import KinematicPlant
from vstb_sim.standin.commander import Commander
from vstb_sim.umbilical import Umbilical

from .conftest import need_namespaces

SUBSET = ["T4.4/front-right", "T4.4/front-left", "S6.1"]
"""Two tests on one scenario's stack (each after another test) and a 'during' panic with a reset after
it: the tests whose runs depended on what ran before them and on the wall clock."""
CLOCK_FIELDS = ("held",)
"""Telemetry about the paced clock, not the rover: whether the tick had been held (a command can arrive
just before or just after the gateway holds the next tick: the same tick runs either way)."""
COUNTER_FIELDS = ("command_id", "seq")
"""What counts the gateway's commands and events across the tests of a stack (not the run's own)."""
PHYSICS_SUBSET = ["T4.8"]
"""Two physics tests on one stack, the second after a reset: T4.8/back once ended three ticks later in
one run of two (its ending event came in after later ticks' telemetry, and the wait advanced)."""
LATE_EVENT_WALL_S = 1.0
"""How late the late-events conductor hears each event (wall): many round trips of a paced advance."""
FIRST_TICK = 2
"""The tick a test's run starts on after the testbed reset (StackSession.reset_testbed); ticks 0 and 1
are the reset itself, logged on either side of the reset event."""
_channels = itertools.count()


# ---- in process: the emulator's reset ---------------------------------------------------------------


class _Rig:
    """An emulator with a plant factory and a commander on one virtual bus, ticked in one thread."""

    def __init__(self) -> None:
        channel = f"vstb-determinism-{next(_channels)}"
        self.emu_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.cmd_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.truth: list[dict] = []
        self.emu = Emulator(
            self._plant((0.0, 0.0, 0.0), 0),
            self.emu_bus,
            config=EmulatorConfig(seed=5),
            faults=FaultSchedule([parse_fault("drive_stall:LM@30")]),
            obstacles=[(6.0, 0.0, 0.3)],
            truth_sink=self.truth.append,
            plant_factory=self._plant,
        )
        self.cmd = Commander(self.cmd_bus)

    @staticmethod
    def _plant(start: tuple[float, float, float], seed: int) -> KinematicPlant:
        umbilical = Umbilical(anchor_x_m=0.0, anchor_y_m=0.0, length_m=10.0)
        if umbilical.distance_m(start[0], start[1]) > umbilical.length_m:
            raise SimInputError(f"start {start} is beyond the cable")
        return KinematicPlant(start=start, umbilical=umbilical)

    def run(self, ticks: int) -> None:
        for _ in range(ticks):
            self.emu.begin_tick()
            self.cmd.poll()
            self.cmd.answer()
            self.emu.finish_tick()  # the answer is already queued on the virtual bus

    def close(self) -> None:
        self.emu.plant.close()
        self.emu_bus.shutdown()
        self.cmd_bus.shutdown()


@pytest.fixture
def rig():
    made = _Rig()
    yield made
    made.close()


def _drive_and_collect(rig: _Rig, ticks: int) -> tuple[list[dict], list[int]]:
    """Drive an arc for `ticks` ticks from where the rig is; the truth and SYNC ticks seen."""
    start = len(rig.truth)
    syncs = len(rig.cmd.received.sync_ticks)
    rig.cmd.drive_arc(geometry.TOP_SPEED_M_S, 0.2)
    rig.run(ticks)
    return rig.truth[start:], rig.cmd.received.sync_ticks[syncs:]


def test_an_emulator_reset_gives_back_the_run_it_started_with_tick_for_tick(rig) -> None:
    first, first_ticks = _drive_and_collect(rig, 40)
    assert first[-1]["x"] > 0.1 and first_ticks[0] == 0  # it drove (steering first), from tick 0
    # leave state behind: a fault now, an obstacle, the anchor walked, more driving
    assert rig.emu.control({"action": "inject_fault", "kind": "drive_stall", "node": "RR"})["status"] == "ok"
    assert rig.emu.control({"action": "add_obstacle", "x": 1.0, "y": 1.0, "radius": 0.5})["status"] == "ok"
    assert rig.emu.control({"action": "move_anchor", "x": 2.0, "y": 0.0})["status"] == "ok"
    rig.run(30)
    reply = rig.emu.control({"action": "reset"})
    assert reply["status"] == "ok" and reply["start"] == [0.0, 0.0, 0.0] and reply["seed"] == 5, reply
    again, again_ticks = _drive_and_collect(rig, 40)
    assert again_ticks == first_ticks
    assert again == first  # bit for bit: truth, tick and sim time
    assert rig.emu.obstacles == [(6.0, 0.0, 0.3)]
    assert [f.as_dict() for f in rig.emu.faults.faults] == [parse_fault("drive_stall:LM@30").as_dict()]
    state = rig.emu.control({"action": "state"})
    assert state["anchor"] == [0.0, 0.0] and state["resets"] == 1


def test_a_reset_that_cannot_be_done_is_rejected_and_changes_nothing(rig) -> None:
    rig.run(3)
    for request, why in (
        ({"action": "reset", "start": [50.0, 0.0, 0.0]}, "beyond the cable"),
        ({"action": "reset", "start": [0.0, float("nan"), 0.0]}, "finite"),
        ({"action": "reset", "start": "origin"}, "'start' must be"),
        ({"action": "reset", "seed": -1}, "'seed' must be"),
        ({"action": "reset", "seed": True}, "'seed' must be"),
    ):
        reply = rig.emu.control(request)
        assert reply["status"] == "rejected" and why in reply["reason"], (request, reply)
    rig.run(1)
    assert rig.emu.tick == 4 and rig.emu.resets == 0
    bare = Emulator(KinematicPlant(), rig.emu_bus)
    reply = bare.control({"action": "reset"})
    assert reply["status"] == "rejected" and "plant factory" in reply["reason"]
    bare.plant.close()


# ---- in process: the model on a restarted testbed -----------------------------------------------------


def _sensors(tick: int, wheel_angle_rad: float, restarted: bool = False) -> Sensors:
    """Every wheel at `wheel_angle_rad` (straight corners), at tick `tick`."""
    drive = tuple(DriveStatus(angle_rad=wheel_angle_rad, rate_rad_s=0.0, current_a=0.0)
                  for _ in geometry.WHEELS)
    steer = tuple(SteerStatus(angle_rad=0.0, current_a=0.0) for _ in geometry.STEERED)
    return Sensors(time_s=tick * geometry.CONTROL_TICK_S, tick=tick, drive=drive, steer=steer,
                   testbed_restarted=restarted)


def test_a_restarted_testbed_is_a_new_run_for_the_model_at_its_start_pose_and_stays_latched() -> None:
    start = (1.0, -2.0, 0.5)
    model = MobilityModel(ModelConfig(start_pose=start))
    for tick in range(20):  # the encoders say every wheel rolled 0.1 rad a tick: the estimate moves on
        model.tick(_sensors(tick, 0.1 * tick))
    moved = model.telemetry()
    assert moved["odometer_m"] > 0.3 and moved["wear"]["wheel_deg"] > 100.0, moved
    model.abort("testbed restarted", estop=True)  # what the gateway does when the tick goes back
    model.tick(_sensors(0, 0.0, restarted=True))
    fresh = model.telemetry()
    assert (fresh["pose"]["x"], fresh["pose"]["y"], fresh["pose"]["heading"]) == start
    assert fresh["odometer_m"] == 0.0 and fresh["wear"] == {"wheel_deg": 0.0, "steer_deg": 0.0,
                                                            "steer_cmd_deg": 0.0}
    assert fresh["estop"] is True and "testbed restarted" in fresh["faults"]  # nothing moves until a reset
    setpoints, _ = model.tick(_sensors(1, 0.0))
    assert not any(setpoints.drive_enable) and not any(setpoints.drive_rate_rad_s)


# ---- live: the campaign ------------------------------------------------------------------------------


def _masked(message: dict) -> dict:
    """A telemetry or event message without what counts the gateway's commands across tests (ids)."""
    out = {k: v for k, v in message.items() if k not in CLOCK_FIELDS and k not in COUNTER_FIELDS}
    if isinstance(out.get("active"), dict):
        out["active"] = {k: v for k, v in out["active"].items() if k != "id"}
    if isinstance(out.get("queue"), list):
        out["queue"] = [{k: v for k, v in q.items() if k != "id"} if isinstance(q, dict) else q
                        for q in out["queue"]]
    return out


def runs_by_test(logs: list[str], end_tick: dict[str, int]) -> dict[str, dict[str, list[str]]]:
    """Per test id, its run as logged, each message as canonical JSON: from its testbed reset (a gateway
    `reset` event at sim time 0) on, the events before `end_tick` (the tick held when the verdict was
    taken), the telemetry and the truth from FIRST_TICK up to `end_tick - 1`. The runs of a
    log are its test runs in the order of its verdicts: the gateway records a verdict (and truth) when it
    hears it, which under load can be after the next test's first messages; so the held tick's truth,
    which may be logged in the next run, is left out, and each tick's last logged sample counts."""
    found: dict[str, dict[str, list[str]]] = {}
    for path in logs:
        runs: list[dict[str, list[str]]] = []
        verdicts: list[str] = []
        with open(path, "rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages(
                    topics=["/events", "/telemetry", "/truth", "/verdicts"], log_time_order=True):
                obj = json.loads(message.data)
                if channel.topic == "/verdicts":
                    verdicts.append(obj["test"])
                    continue
                if channel.topic == "/events":
                    obj = obj["event"]
                    if obj.get("kind") == "reset" and obj.get("time_s") == 0.0:
                        runs.append(defaultdict(list))
                        continue
                if not runs:
                    continue
                stream = channel.topic.strip("/")
                if stream == "events" or int(obj.get("tick", -1)) >= FIRST_TICK:
                    runs[-1][stream].append(json.dumps(_masked(obj), sort_keys=True))
        assert len(runs) == len(verdicts), (path, len(runs), verdicts)
        for test_id, run in zip(verdicts, runs, strict=True):
            last = end_tick[test_id]
            end_s = last * geometry.CONTROL_TICK_S
            run["events"] = [m for m in run["events"] if json.loads(m)["time_s"] < end_s]
            for stream in ("telemetry", "truth"):  # by tick, the last logged one: a stale sample of the
                by_tick = {json.loads(m)["tick"]: m for m in run[stream]}  # previous run may come first
                run[stream] = [by_tick[t] for t in sorted(by_tick) if t < last]
            found[test_id] = run
    return found


def assert_same_runs(a, b, what: str) -> None:
    """Same verdicts, truth poses and logged runs, test for test; the first difference if not."""
    assert [(r.test.test_id, r.passed, r.reason.split("; log:")[0]) for r in a.results] == \
        [(r.test.test_id, r.passed, r.reason.split("; log:")[0]) for r in b.results], what
    assert all(r.passed for r in a.results), [r.reason for r in a.results if not r.passed]
    poses = [(r.test.test_id, r.truth_pose, s.truth_pose) for r, s in zip(a.results, b.results, strict=True)]
    assert all(p == q for _, p, q in poses), f"{what}: truth poses differ: {poses}"
    ends = [(r.test.test_id, r.sim_s, s.sim_s) for r, s in zip(a.results, b.results, strict=True)]
    assert all(p == q for _, p, q in ends), f"{what}: the verdicts were taken at other sim times: {ends}"
    end_tick = {test_id: round(sim_s / geometry.CONTROL_TICK_S) for test_id, sim_s, _ in ends}
    runs_a, runs_b = runs_by_test(a.logs, end_tick), runs_by_test(b.logs, end_tick)
    assert sorted(runs_a) == sorted(runs_b) == sorted(r.test.test_id for r in a.results), (sorted(runs_a),
                                                                                            sorted(runs_b))
    for test_id, run in runs_a.items():
        other = runs_b[test_id]
        for stream in ("truth", "telemetry", "events"):
            x, y = run.get(stream, []), other.get(stream, [])
            first = next((i for i, (p, q) in enumerate(zip(x, y, strict=False)) if p != q), None)
            assert x and first is None and len(x) == len(y), (
                f"{what}: {test_id} {stream}: {len(x)} and {len(y)} messages, the first difference at "
                f"{first}: {x[first][:300] if first is not None else ''} / "
                f"{y[first][:300] if first is not None else ''}")


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory):
    """The SUBSET campaign of seed 11 run as `name` with `jobs` workers, each name run once per module (a
    test alone runs what it needs; together they share the first --jobs 1 run)."""
    need_namespaces()
    runs: dict[str, object] = {}
    folder = tmp_path_factory.mktemp("determinism")

    def run(name: str, jobs: int):
        if name not in runs:
            runs[name] = run_campaign(None, folder / name, plant="kinematic", seed=11, jobs=jobs, only=SUBSET)
        return runs[name]

    return run


def test_the_same_seed_twice_gives_bit_identical_runs_with_one_worker(campaign) -> None:
    assert_same_runs(campaign("jobs1-a", 1), campaign("jobs1-b", 1), "--jobs 1 twice")


def test_one_worker_and_two_workers_give_bit_identical_runs(campaign) -> None:
    one, two = campaign("jobs1-a", 1), campaign("jobs2", 2)
    assert len(two.logs) == 2  # two stacks: each test ran after different tests than with one worker
    assert_same_runs(one, two, "--jobs 1 against --jobs 2")


def test_the_same_seed_twice_gives_bit_identical_runs_on_the_physics_plant(tmp_path: Path) -> None:
    need_namespaces()
    runs = [run_campaign(None, tmp_path / name, plant="physics", seed=5, jobs=1, only=PHYSICS_SUBSET)
            for name in ("physics-a", "physics-b")]
    assert [r.test.test_id for r in runs[0].results] == ["T4.8/back", "T4.8/back-left"]
    assert_same_runs(runs[0], runs[1], "physics, --jobs 1 twice")


# ---- live: a paced wait and events that come in late ---------------------------------------------------


class _LateEvents(Conductor):
    """A conductor that hears every event LATE_EVENT_WALL_S late, telemetry and truth on time: what a
    loaded machine does to zenoh's events callback thread (each subscriber has its own)."""

    def _on_event(self, event: dict) -> None:
        time.sleep(LATE_EVENT_WALL_S)
        super()._on_event(event)


def test_a_paced_wait_for_an_ending_does_not_advance_before_the_ending_event_is_in(tmp_path: Path) -> None:
    """The command ends on tick c and the gateway holds tick c + 1 (an idle rover). A wait for the ending
    must not release the held tick while the ending's event is on its way: it would end some ticks
    later in each run, as many as round trips fit into the delay (T4.8/back in the physics soak)."""
    need_namespaces()
    with Stack(plant="kinematic", terrain="flat", seed=3, run_dir=tmp_path, gateway_args=GATEWAY_ARGS,
               sim_args=SIM_ARGS) as stack, \
            _LateEvents.connect(stack.zenoh_port, client_id="late-tc", log_path=str(stack.log_path)) as tc:
        reply = tc.send_and_assert("NAV_GOAL", {"x_m": 3.0, "y_m": 0.5})
        assert reply.command_id is not None
        ended = tc.await_completion(reply.command_id, timeout_sim_s=10.0)
        status = tc.client.status()
    ended_tick = round(float(ended["time_s"]) / geometry.CONTROL_TICK_S)
    assert status["held"] is True
    assert status["tick"] == ended_tick, (
        f"the command ended on tick {ended_tick}, and the wait released the ticks up to {status['tick']}")
    assert ended["seq"] <= status["event_seq"]
