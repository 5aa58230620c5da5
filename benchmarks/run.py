"""The measurements behind `vstb bench`, each side by side with its limit in the same run.

A figure on its own says little on a shared, noisy machine; a figure next to its limit, measured
in the same run under the same load, gives a ratio that does. The sections:

- campaign: the default campaign (procedures.campaign.run_campaign) on the physics and on the
  kinematic plant, wall and sim time, against the bare pybullet step rate of the same rover model
  with no I/O (vstb_sim.physics.PhysicsPlant.bare_step_rate_hz);
- gateway: benchmarks.gateway.bench_saturated_bus (8,000 frames/s offered), against the raw python-can
  throughput of the same transport (one sender bus, one receiver bus, nothing else);
- panic: benchmarks.gateway.bench_panic_latency (zenoh request -> ESTOP on the bus), and ESTOP -> all six
  wheels reporting zero rate in the emulator (a whole Stack on the kinematic plant);
- arcs: firmware_model.arcs.arc_to / arc_until_to per call, closed-form and bisection cases, against
  the control tick;
- mcap: messages/s through logs.recorder.Recorder against the bare mcap Writer doing the same work.

`run_benchmarks(json_path, markdown_path)` runs them and writes both files.
"""

from __future__ import annotations

import json
import math
import os
import platform
import shutil
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from benchmarks.errors import BenchError
from benchmarks.montecarlo import bench_montecarlo
from benchmarks.montecarlo import table_rows as montecarlo_rows

SECTIONS: tuple[str, ...] = ("campaign", "gateway", "tick", "panic", "arcs", "mcap")
SECTIONS += ("foxglove",)  # benchmarks/foxglove.py: the Foxglove view derived when a log closes
SECTIONS += ("montecarlo",)  # benchmarks/montecarlo.py: runs/hour on 1 and 2 Dask workers, overhead

SATURATED_FPS = 8000.0
"""The bus load of the gateway benchmark (frames/s): well above the ~100 frames/s of a lockstep tick."""
BUSY_PROCESSES = 2
"""CPU-bound processes beside the gateway in the starved run of the bus-load figure (one per core here)."""


# ---------------------------------------------------------------- helpers


def per_call_us(fn: Callable[[], object], *, batch_s: float = 0.02, repeats: int = 7) -> float:
    """Median wall time of one call of `fn` (microseconds) over `repeats` batches of about `batch_s` each."""
    calls = 1
    while True:
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        elapsed = time.perf_counter() - start
        if elapsed >= batch_s or calls >= 1 << 20:
            break
        calls *= 2
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter() - start) / calls)
    return statistics.median(samples) * 1e6


def _ratio(value: float, limit: float) -> float:
    """value / limit, NaN where either is missing or the limit is zero."""
    if not (isinstance(value, int | float) and isinstance(limit, int | float)) or not limit:
        return math.nan
    return value / limit


# ---------------------------------------------------------------- arcs


ARC_TO_CLOSED_FORM = ((3.0, 1.0), 10.0, 0.5)
"""goal (m), arc_length (m), waydisc (m): the waydisc is reachable, so theta = 2 atan2(y, x + w)."""
ARC_TO_BISECTION = ((10.0, 5.0), 2.0, 0.5)
"""The commanded length is short of the waydisc: eq. (4) has no closed form, scan and bisect."""
ARC_UNTIL_TO_CLOSED_FORM = ((4.0, 1.0), 6.0, 0.6, 0.3)
"""goal (m), arc_length (m), delta_heading (rad), waydisc (m): a curved arc, closed-form stops."""
ARC_UNTIL_TO_BISECTION = ((4.0, 0.05), 6.0, 1e-4, 0.3)
"""A nearly straight arc (|theta| below SMALL_THETA_RAD): stops by bracketing and bisection."""


def bench_arcs() -> dict[str, Any]:
    """Per-call time of arc_to and arc_until_to (us), each case checked to take the path it is named for."""
    from firmware_model import arcs
    from firmware_model.geometry import CONTROL_TICK_S

    goal, length, disc = ARC_TO_CLOSED_FORM
    plan = arcs.arc_to(goal, length, disc)
    if plan.reason != "waydisc":
        raise BenchError(f"arc_to closed-form case {ARC_TO_CLOSED_FORM} took the {plan.reason!r} path")
    goal_b, length_b, disc_b = ARC_TO_BISECTION
    plan_b = arcs.arc_to(goal_b, length_b, disc_b)
    if plan_b.reason != "pointing":
        raise BenchError(f"arc_to bisection case {ARC_TO_BISECTION} took the {plan_b.reason!r} path")
    ug, ul, ut, uw = ARC_UNTIL_TO_CLOSED_FORM
    vg, vl, vt, vw = ARC_UNTIL_TO_BISECTION
    if not abs(ut) >= arcs.SMALL_THETA_RAD > abs(vt):
        raise BenchError(f"arc_until_to cases must straddle SMALL_THETA_RAD={arcs.SMALL_THETA_RAD}")
    stop = arcs.arc_until_to(ug, ul, ut, uw)
    stop_b = arcs.arc_until_to(vg, vl, vt, vw)
    for name, s in (("closed-form", stop), ("bisection", stop_b)):
        if not 0.0 < s.fraction < 1.0:
            raise BenchError(f"arc_until_to {name} case stopped at fraction {s.fraction} ({s.reason}): "
                             "it must stop part way to exercise the root finding")

    arc_to_us = per_call_us(lambda: arcs.arc_to(goal, length, disc))
    arc_to_bisect_us = per_call_us(lambda: arcs.arc_to(goal_b, length_b, disc_b))
    until_us = per_call_us(lambda: arcs.arc_until_to(ug, ul, ut, uw))
    until_bisect_us = per_call_us(lambda: arcs.arc_until_to(vg, vl, vt, vw))
    tick_us = CONTROL_TICK_S * 1e6
    return {
        "arc_to_us": round(arc_to_us, 2),
        "arc_to_bisection_us": round(arc_to_bisect_us, 2),
        "arc_until_to_us": round(until_us, 2),
        "arc_until_to_bisection_us": round(until_bisect_us, 2),
        "tick_budget_us": tick_us,
        "worst_fraction_of_tick": max(arc_to_us, arc_to_bisect_us, until_us, until_bisect_us) / tick_us,
        "cases": {
            "arc_to": {"args": ARC_TO_CLOSED_FORM, "reason": plan.reason},
            "arc_to_bisection": {"args": ARC_TO_BISECTION, "reason": plan_b.reason},
            "arc_until_to": {"args": ARC_UNTIL_TO_CLOSED_FORM, "reason": stop.reason,
                             "fraction": stop.fraction},
            "arc_until_to_bisection": {"args": ARC_UNTIL_TO_BISECTION, "reason": stop_b.reason,
                                       "fraction": stop_b.fraction},
        },
    }


# ---------------------------------------------------------------- MCAP


def _mcap_workload(ticks: int) -> list[tuple]:
    """What a lockstep tick records: 14 frames in (status x10, umbilical, two HAZARD, SYNC), 11 command
    frames out, one telemetry object.

    Items are ("can", direction, id, data) or ("json", topic, message).
    """
    from firmware_model.geometry import CONTROL_TICK_S
    from wire.codec import DRIVE_CMD, DRIVE_STATUS, STEER_CMD, STEER_STATUS, frame_id

    rx_ids = [frame_id(name) for name in (*DRIVE_STATUS.values(), *STEER_STATUS.values(), "UMBILICAL_STATUS",
                                          "HAZARD", "HAZARD", "SYNC")]
    tx_ids = [frame_id(name) for name in (*DRIVE_CMD.values(), *STEER_CMD.values(), "GATEWAY_HEARTBEAT")]
    telemetry = {"time_s": 0.0, "tick": 0, "pose": {"x": 1.25, "y": -0.5, "heading": 0.3},
                 "goal": [4.0, 1.0], "drive": [0.168] * 6, "steer": [0.1, -0.1, 0.1, -0.1],
                 "wear": {"wheel_deg": 1234.5, "steer_deg": 88.0}, "umbilical": {"paid_out_m": 2.0},
                 "mode": {"guarded": False, "vo": True}, "faults": [], "estop": False, "active": 3,
                 "queue": 0}
    items: list[tuple] = []
    payload = bytes(range(8))
    for k in range(ticks):
        items.extend(("can", "rx", can_id, payload) for can_id in rx_ids)
        items.extend(("can", "tx", can_id, payload) for can_id in tx_ids)
        items.append(("json", "/telemetry", {**telemetry, "tick": k, "time_s": k * CONTROL_TICK_S}))
    return items


def _bare_mcap(path: Path, items: list[tuple]) -> float:
    """Seconds for the recorder's MCAP writer alone (`logs.recorder.open_mcap_sink`: the same schemas,
    chunk size and compression), in one thread, to write `items`."""
    from logs import schemas
    from logs.recorder import open_mcap_sink

    start = time.perf_counter()
    sink = open_mcap_sink(path)
    can_channel = {"rx": sink.channels["/can/rx"], "tx": sink.channels["/can/tx"]}
    for item in items:
        t = time.time_ns()
        if item[0] == "can":
            can_channel[item[1]].log(schemas.pack_can(item[2], item[3]), log_time=t)
        else:
            sink.channels[item[1]].log(json.dumps(item[2], separators=(",", ":")).encode(), log_time=t)
    sink.writer.close()
    return time.perf_counter() - start


def _recorder_mcap(path: Path, items: list[tuple]) -> tuple[float, int, int]:
    """Seconds from the first record to a closed file through the Recorder; (seconds, written, dropped)."""
    from logs.recorder import Recorder

    start = time.perf_counter()
    rec = Recorder(path)
    for item in items:
        if item[0] == "can":
            rec.record_can(item[1], item[2], item[3])
        else:
            rec.record(item[1], item[2])
    stats = rec.close()
    return time.perf_counter() - start, stats.written, stats.dropped


def bench_mcap(work_dir: Path, *, ticks: int = 4000, rounds: int = 3) -> dict[str, Any]:
    """Messages/s through the Recorder and through the bare Writer, alternating, best of `rounds` each."""
    from firmware_model.geometry import CONTROL_TICK_S
    from logs.review import read_log

    items = _mcap_workload(ticks)
    work_dir.mkdir(parents=True, exist_ok=True)
    bare_s, rec_s = [], []
    written = dropped = 0
    for r in range(rounds):
        bare_s.append(_bare_mcap(work_dir / f"bare-{r}.mcap", items))
        seconds, written, dropped = _recorder_mcap(work_dir / f"recorder-{r}.mcap", items)
        rec_s.append(seconds)
    data = read_log(work_dir / f"recorder-{rounds - 1}.mcap")
    readable = data.messages_by_topic["/can/rx"] + data.messages_by_topic["/can/tx"] + \
        data.messages_by_topic["/telemetry"]
    if readable != len(items):
        raise BenchError(f"the recorder's MCAP holds {readable} of the {len(items)} messages written")
    recorder_msgs_s = len(items) / min(rec_s)
    bare_msgs_s = len(items) / min(bare_s)
    return {
        "recorder_msgs_s": round(recorder_msgs_s),
        "bare_msgs_s": round(bare_msgs_s),
        "recorder_over_bare": round(recorder_msgs_s / bare_msgs_s, 3),
        "messages": len(items),
        "recorder_dropped": dropped,
        "recorder_written": written,
        "needed_msgs_s": round(SATURATED_FPS + 1.0 / CONTROL_TICK_S * 12),
    }


# ---------------------------------------------------------------- raw transport


def raw_transport_fps(can_spec: str, frames: int = 20000) -> dict[str, Any]:
    """Frames/s one python-can receiver takes off `can_spec` while one sender sends as fast as it can."""
    import can

    from wire.transport import open_bus

    tx = open_bus(can_spec)
    rx = open_bus(can_spec)
    received: list[float] = []
    stop = threading.Event()

    def receive() -> None:
        while not stop.is_set():
            msg = rx.recv(timeout=0.05)
            if msg is not None:
                received.append(time.perf_counter())

    thread = threading.Thread(target=receive, name="bench-raw-rx", daemon=True)
    thread.start()
    try:
        msg = can.Message(arbitration_id=0x700, data=bytes(8), is_extended_id=False)
        time.sleep(0.05)
        t0 = time.perf_counter()
        for _ in range(frames):
            tx.send(msg)
        send_s = time.perf_counter() - t0
        deadline = time.monotonic() + 5.0
        last = -1
        while time.monotonic() < deadline and len(received) != last:
            last = len(received)
            time.sleep(0.2)
    finally:
        stop.set()
        thread.join()
        tx.shutdown()
        rx.shutdown()
    if len(received) < 2:
        raise BenchError(f"raw transport {can_spec}: only {len(received)} of {frames} frames arrived")
    rx_s = received[-1] - t0
    return {"frames_sent": frames, "frames_received": len(received), "send_fps": round(frames / send_s),
            "receive_fps": round(len(received) / rx_s)}


# ---------------------------------------------------------------- gateway


def bench_gateway(work_dir: Path, *, duration_s: float) -> dict[str, Any]:
    """benchmarks.gateway.bench_saturated_bus at SATURATED_FPS, then raw python-can on a transport like it."""
    from benchmarks.gateway import bench_saturated_bus
    from firmware_model.geometry import CONTROL_TICK_S
    from wire.netns import PrivateNamespace
    from wire.transport import DEFAULT_GROUP, vcan0_present

    load = bench_saturated_bus(duration_s=duration_s, frames_per_s=SATURATED_FPS,
                               run_dir=str(work_dir / "saturated"))
    starved = bench_saturated_bus(duration_s=duration_s, frames_per_s=SATURATED_FPS,
                                  run_dir=str(work_dir / "saturated-starved"), busy_processes=BUSY_PROCESSES)
    if vcan0_present():
        raw = raw_transport_fps("socketcan:vcan0")
    else:
        with PrivateNamespace() as ns:
            raw = raw_transport_fps(f"udp_multicast:{DEFAULT_GROUP}@{ns.name}")
    return {
        "offered_fps": load["frames_per_s"],
        "lost_frames": load["frames_lost"],
        "tick_p50_ms": load["tick_latency_p50_ms"],
        "tick_p99_ms": load["tick_latency_p99_ms"],
        "raw_transport_fps": raw["receive_fps"],
        "raw_transport": raw,
        "tick_budget_ms": CONTROL_TICK_S * 1e3,
        "frames_sent": load["frames_sent"],
        "frames_lost_by_id": load["frames_lost_by_id"],
        "missed_heartbeats": load["missed_heartbeats"],
        "ticks": load["ticks"],
        "duration_s": load["duration_s"],
        "load_average": load["load_average_before"],
        "starved": {key: starved[key] for key in (
            "busy_processes", "frames_per_s", "frames_sent", "frames_lost", "frames_lost_by_id",
            "tick_latency_p50_ms", "tick_latency_p99_ms", "missed_heartbeats", "gateway_cpu_fraction",
            "load_average_before")},
    }


# ---------------------------------------------------------------- tick


def bench_tick(work_dir: Path, *, ticks: int) -> dict[str, Any]:
    """benchmarks.tickpath.bench_tick_path: one lockstep tick's critical path, in segments, from the wire."""
    from benchmarks.tickpath import bench_tick_path
    from firmware_model.geometry import CONTROL_TICK_S

    return {**bench_tick_path(work_dir, ticks=ticks), "tick_budget_ms": CONTROL_TICK_S * 1e3,
            "load_average": round(os.getloadavg()[0], 2)}


# ---------------------------------------------------------------- panic


def estop_to_zero(work_dir: Path, *, samples: int) -> dict[str, Any]:
    """On a whole Stack (kinematic plant, lockstep): drive, panic, and time ESTOP on the bus -> all six
    DRIVE_STATUS rates at zero (wall ms, and sim s from the SYNC frames around it)."""
    from benchmarks.gateway import percentile
    from gateway.stack import Stack
    from procedures.client import GroundClient
    from wire.codec import DRIVE_STATUS, Codec
    from wire.transport import open_bus

    codec = Codec()
    drive_ids = {codec.frame_id(DRIVE_STATUS[w]): w for w in DRIVE_STATUS}
    sync_id, estop_id = codec.frame_id("SYNC"), codec.frame_id("ESTOP")
    wall_ms: list[float] = []
    sim_s: list[float] = []
    with Stack(plant="kinematic", terrain="flat", run_dir=work_dir / "estop") as stack:
        bus = open_bus(stack.can_spec)
        frames: list[tuple[float, Any]] = []
        lock = threading.Lock()
        stop = threading.Event()

        def listen() -> None:
            while not stop.is_set():
                msg = bus.recv(timeout=0.05)
                if msg is not None:
                    with lock:
                        frames.append((time.perf_counter(), msg))

        thread = threading.Thread(target=listen, name="bench-estop-listener", daemon=True)
        thread.start()
        client = GroundClient(stack.zenoh_port, "bench-estop")
        try:
            if not client.take_authority().held:
                raise BenchError("the bench client could not take command authority")
            for i in range(samples):
                reply = client.command("ARC", {"arc_length_m": 3.0, "delta_heading_rad": 0.0})
                if not reply.accepted:
                    raise BenchError(f"ARC for the ESTOP sample was rejected: {reply.reason}")
                rates: dict[str, float] = {}
                moving = _wait_frames(frames, lock,
                                      lambda f, r=rates: _all_moving(f, drive_ids, codec, r), 20.0)
                if not moving:
                    raise BenchError(f"sample {i}: the wheels never all turned after ARC")
                with lock:
                    mark = len(frames)
                client.panic(f"bench sample {i}")
                result = _wait_frames(frames, lock, lambda f, m=mark: _zero_after_estop(
                    f, m, drive_ids, sync_id, estop_id, codec), 20.0)
                if not result:
                    raise BenchError(f"sample {i}: no ESTOP followed by all wheels at zero")
                wall_ms.append(result[0] * 1e3)
                sim_s.append(result[1])
                answer = client.reset()
                if answer.get("status") != "reset":
                    raise BenchError(f"reset after sample {i} was refused: {answer}")
        finally:
            stop.set()
            thread.join()
            client.close()
            bus.shutdown()
    return {"estop_to_zero_p50_ms": round(percentile(wall_ms, 50), 3),
            "estop_to_zero_p99_ms": round(percentile(wall_ms, 99), 3),
            "estop_to_zero_sim_max_s": round(max(sim_s), 3), "estop_samples": len(wall_ms)}


def _wait_frames(frames: list, lock: threading.Lock, check: Callable[[list], Any], timeout_s: float) -> Any:
    """Call check(copy of frames) until it returns something true or timeout_s (wall) passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with lock:
            snapshot = list(frames)
        found = check(snapshot)
        if found:
            return found
        time.sleep(0.01)
    return None


def _all_moving(frames: list, drive_ids: dict[int, str], codec: Any, rates: dict[str, float]) -> bool:
    """True once the latest DRIVE_STATUS of every wheel reports a rate above a tenth of the top rate."""
    from firmware_model.geometry import TOP_WHEEL_RATE_RAD_S

    for _, msg in frames[-60:]:
        if msg.arbitration_id in drive_ids:
            d = codec.decode(msg)
            if d is not None:
                rates[drive_ids[msg.arbitration_id]] = float(d.signals["RATE"])
    return len(rates) == len(drive_ids) and all(abs(r) > 0.1 * TOP_WHEEL_RATE_RAD_S for r in rates.values())


def _zero_after_estop(frames: list, mark: int, drive_ids: dict[int, str], sync_id: int, estop_id: int,
                      codec: Any) -> tuple[float, float] | None:
    """(wall s, sim s) from the first ESTOP frame at or after index `mark` to the SYNC closing the first
    burst with all six rates zero; the sim time counts from the SYNC before the ESTOP."""
    t_estop = None
    sim_at_estop_ms = None
    last_sync_ms = None
    rates: dict[str, float] = {}
    start = max(0, mark - 200)  # a tick carries ~26 frames: this reaches back past the previous SYNC
    for index, (t, msg) in enumerate(frames[start:], start):
        if msg.arbitration_id == estop_id and t_estop is None and index >= mark:
            t_estop, sim_at_estop_ms = t, last_sync_ms
        elif msg.arbitration_id in drive_ids:
            d = codec.decode(msg)
            if d is not None:
                rates[drive_ids[msg.arbitration_id]] = float(d.signals["RATE"])
        elif msg.arbitration_id == sync_id:
            d = codec.decode(msg)
            if d is None:
                continue
            last_sync_ms = int(d.signals["SIM_TIME_MS"])
            if t_estop is not None and len(rates) == len(drive_ids) and all(
                    abs(r) < 1e-3 for r in rates.values()):
                sim = (last_sync_ms - sim_at_estop_ms) / 1e3 if sim_at_estop_ms is not None else math.nan
                return t - t_estop, sim
            if t_estop is not None:
                rates.clear()  # judge each burst on its own
    return None


def bench_panic(work_dir: Path, *, samples: int, stop_samples: int) -> dict[str, Any]:
    """benchmarks.gateway.bench_panic_latency, plus ESTOP -> wheels at zero on a whole Stack."""
    from benchmarks.gateway import bench_panic_latency
    from firmware_model.geometry import CONTROL_TICK_S

    latency = bench_panic_latency(samples=samples, run_dir=str(work_dir / "panic"))
    if latency["estops_seen"] < samples:
        raise BenchError(f"panic: only {latency['estops_seen']} of {samples} panics put ESTOP on the bus")
    stops = estop_to_zero(work_dir, samples=stop_samples)
    return {
        "p50_ms": latency["panic_to_estop_p50_ms"],
        "p99_ms": latency["panic_to_estop_p99_ms"],
        "reply_p50_ms": latency["panic_reply_p50_ms"],
        "reply_p99_ms": latency["panic_reply_p99_ms"],
        "samples": samples,
        "tick_budget_ms": CONTROL_TICK_S * 1e3,
        **stops,
        "stop_bound_sim_s": stop_bound_sim_s(),
    }


def stop_bound_sim_s() -> float:
    """The fastest stop the actuators allow (s of sim time): from top rate at the acceleration limit,
    rounded up to whole ticks, plus the tick in which ESTOP arrives."""
    from firmware_model.geometry import CONTROL_TICK_S
    from vstb_sim.actuators import ActuatorLimits

    limits = ActuatorLimits()
    ticks = math.ceil(limits.top_wheel_rate_rad_s / limits.wheel_accel_rad_s2 / CONTROL_TICK_S - 1e-9)
    return (ticks + 1) * CONTROL_TICK_S


# ---------------------------------------------------------------- campaign


QUICK_CAMPAIGN = ["T3.4/front", "T4.4"]
"""--quick: one ARC_TO test and one ARC_UNTIL_TO scenario of the default matrix."""


def bare_physics_rtf(terrain: str) -> dict[str, float]:
    """Sim seconds per wall second of pybullet stepping the same rover model with no I/O."""
    from vstb_sim.physics import PhysicsPlant
    from vstb_sim.terrain import make_terrain

    plant = PhysicsPlant(make_terrain(terrain), settle_s=0.1)
    try:
        rate_hz = plant.bare_step_rate_hz(steps=2000)
        return {"bare_step_hz": round(rate_hz, 1), "physics_step_s": plant.physics_step_s,
                "bare_physics_rtf": round(rate_hz * plant.physics_step_s, 2)}
    finally:
        plant.close()


def bench_campaign(work_dir: Path, *, quick: bool) -> dict[str, Any]:
    """The default campaign on both plants (wall and sim time) and the bare pybullet rate beside it."""
    from procedures.campaign import run_campaign
    from procedures.matrix import DEFAULT_MATRIX, load_matrix

    only = QUICK_CAMPAIGN if quick else None
    work_dir.mkdir(parents=True, exist_ok=True)
    matrix_path = work_dir / "matrix.toml"  # one copy: both plants run the very same matrix
    shutil.copyfile(DEFAULT_MATRIX, matrix_path)
    matrix = load_matrix(matrix_path)
    terrain = matrix.terrain or "marsyard"
    bare_before = bare_physics_rtf(terrain)  # before and after: the reference sees the same machine load
    runs = {}
    for plant in ("physics", "kinematic"):
        result = run_campaign(matrix_path, work_dir / f"campaign-{plant}", plant=plant, only=only)
        if not result.sim_s > 0:
            reasons = sorted({r.reason for r in result.results if not r.passed})[:3]
            raise BenchError(f"campaign on {plant}: no sim time ran; failures: {reasons}")
        runs[plant] = result
    bare_after = bare_physics_rtf(terrain)
    bare = {key: round((bare_before[key] + bare_after[key]) / 2, 2)
            for key in ("bare_physics_rtf", "bare_step_hz")}
    phys, kin = runs["physics"], runs["kinematic"]
    stack_rtf = phys.sim_s / phys.wall_s
    return {
        "physics_wall_s": round(phys.wall_s, 2),
        "physics_sim_s": round(phys.sim_s, 2),
        "kinematic_wall_s": round(kin.wall_s, 2),
        "kinematic_sim_s": round(kin.sim_s, 2),
        "bare_physics_rtf": bare["bare_physics_rtf"],
        "stack_rtf": round(stack_rtf, 2),
        "kinematic_rtf": round(kin.sim_s / kin.wall_s, 2),
        "stack_over_bare": round(stack_rtf / bare["bare_physics_rtf"], 4),
        "bare_step_hz": bare["bare_step_hz"],
        "bare_physics_rtf_before_after": [bare_before["bare_physics_rtf"], bare_after["bare_physics_rtf"]],
        "physics_step_s": bare_after["physics_step_s"],
        "tests": phys.summary["total"],
        "physics_passed": phys.summary["passed"],
        "kinematic_passed": kin.summary["passed"],
        "subset": only or "all",
    }


# ---------------------------------------------------------------- report


def table_rows(results: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """(figure, measured, limit measured or stated in the same run, ratio) rows for the Markdown table."""
    rows: list[tuple[str, str, str, str]] = []

    def ratio(value: float, limit: float, goal: str) -> str:
        r = _ratio(value, limit)
        return "n/a" if math.isnan(r) else f"{r:.3g} ({goal})"

    c = results.get("campaign")
    if c:
        rows.append((f"campaign, physics plant ({c['tests']} tests, {c['physics_passed']} passed)",
                     f"{c['physics_wall_s']:.1f} s wall for {c['physics_sim_s']:.1f} s sim "
                     f"(RTF {c['stack_rtf']:.2f})",
                     f"bare pybullet RTF {c['bare_physics_rtf']:.1f}",
                     ratio(c["stack_rtf"], c["bare_physics_rtf"], "share of bare speed")))
        rows.append((f"campaign, kinematic plant ({c['kinematic_passed']} passed)",
                     f"{c['kinematic_wall_s']:.1f} s wall for {c['kinematic_sim_s']:.1f} s sim "
                     f"(RTF {c['kinematic_rtf']:.2f})",
                     f"physics campaign RTF {c['stack_rtf']:.2f}",
                     ratio(c["kinematic_rtf"], c["stack_rtf"], ">= 1")))
    g = results.get("gateway")
    if g:
        rows.append(("gateway bus load offered", f"{g['offered_fps']:.0f} frames/s",
                     f"raw python-can {g['raw_transport_fps']:.0f} frames/s",
                     ratio(g["offered_fps"], g["raw_transport_fps"], "share of raw")))
        rows.append(("frames lost to MCAP under that load", f"{g['lost_frames']} of {g['frames_sent']}",
                     "0", "goal 0"))
        rows.append(("tick latency p50 / p99 (SYNC -> GATEWAY_HEARTBEAT)",
                     f"{g['tick_p50_ms']:.2f} / {g['tick_p99_ms']:.2f} ms",
                     f"control tick {g['tick_budget_ms']:.0f} ms",
                     ratio(g["tick_p99_ms"], g["tick_budget_ms"], "p99, <= 1")))
        st = g.get("starved")
        if st:
            rows.append((f"the same with {st['busy_processes']} busy-loop processes beside it: lost, "
                         "tick p50 / p99",
                         f"{st['frames_lost']} of {st['frames_sent']}, {st['tick_latency_p50_ms']:.2f} / "
                         f"{st['tick_latency_p99_ms']:.2f} ms (gateway CPU {st['gateway_cpu_fraction']:.2f} "
                         f"of a core)", "0 lost", "goal 0"))
    t = results.get("tick")
    if t:
        rows.append(("one lockstep tick on the wire, p50 (kinematic Stack driving an arc; on the namespace "
                     "wire its commands and its status frames are one burst datagram each: spans ~0)",
                     f"{t['tick_total_p50_ms']:.2f} ms: gateway reaction {t['gateway_reaction_p50_ms']:.2f}"
                     f" + commands {t['command_burst_p50_ms']:.2f} + emulator step "
                     f"{t['emulator_step_p50_ms']:.2f} + status burst {t['status_burst_p50_ms']:.2f}",
                     f"control tick {t['tick_budget_ms']:.0f} ms",
                     ratio(t["tick_total_p50_ms"], t["tick_budget_ms"], "1 / real-time factor")))
        rows.append(("SYNC(k) -> every command of tick k on the wire, p50 / p99",
                     f"{t['sync_to_heartbeat_p50_ms']:.2f} / {t['sync_to_heartbeat_p99_ms']:.2f} ms",
                     f"control tick {t['tick_budget_ms']:.0f} ms",
                     ratio(t["sync_to_heartbeat_p99_ms"], t["tick_budget_ms"], "p99, <= 1")))
    p = results.get("panic")
    if p:
        rows.append(("panic: zenoh request -> ESTOP on the bus, p50 / p99",
                     f"{p['p50_ms']:.2f} / {p['p99_ms']:.2f} ms",
                     f"control tick {p['tick_budget_ms']:.0f} ms",
                     ratio(p["p99_ms"], p["tick_budget_ms"], "p99, <= 1")))
        rows.append(("panic: ESTOP -> all wheels at zero in the emulator, p50 / p99",
                     f"{p['estop_to_zero_p50_ms']:.1f} / {p['estop_to_zero_p99_ms']:.1f} ms wall, "
                     f"<= {p['estop_to_zero_sim_max_s']:.3f} s sim",
                     f"actuator stopping bound {p['stop_bound_sim_s']:.3f} s sim",
                     ratio(p["estop_to_zero_sim_max_s"], p["stop_bound_sim_s"], "sim, <= 1")))
    a = results.get("arcs")
    if a:
        tick = a["tick_budget_us"]
        for key, label in (("arc_to_us", "arc_to, closed form"), ("arc_to_bisection_us", "arc_to, bisection"),
                           ("arc_until_to_us", "arc_until_to, closed form"),
                           ("arc_until_to_bisection_us", "arc_until_to, bisection")):
            rows.append((f"{label}, per call", f"{a[key]:.1f} us", f"control tick {tick / 1e3:.0f} ms",
                         ratio(a[key], tick, "<= 1")))
    m = results.get("mcap")
    if m:
        rows.append(("MCAP: recorder (queue + writer thread), messages/s", f"{m['recorder_msgs_s']:,}",
                     f"its MCAP writer alone {m['bare_msgs_s']:,}",
                     ratio(m["recorder_msgs_s"], m["bare_msgs_s"], "share of bare")))
        rows.append(("MCAP: recorder against what a saturated bus needs", f"{m['recorder_msgs_s']:,}",
                     f"{m['needed_msgs_s']:,} messages/s needed",
                     ratio(m["recorder_msgs_s"], m["needed_msgs_s"], ">= 1")))
    rows.extend(montecarlo_rows(results))
    return rows


def to_markdown(results: dict[str, Any]) -> str:
    """The figures as a Markdown table, with the command and machine that produced them."""
    meta = results["meta"]
    lines = [
        f"Measured {meta['date_utc']} on {meta['cpus']} CPU(s), Python {meta['python']}, "
        f"with `{meta['command']}`.",
        "",
        "| figure | measured | limit (same run) | ratio |",
        "|---|---|---|---|",
    ]
    for row in table_rows(results) + _foxglove().table_rows(results):
        lines.append("| " + " | ".join(row) + " |")
    for name, error in meta.get("errors", {}).items():
        lines.append(f"| {name} | not measured: {error} | | |")
    return "\n".join(lines) + "\n"


def _foxglove() -> Any:
    import benchmarks.foxglove

    return benchmarks.foxglove


def run_benchmarks(json_path: str | os.PathLike[str], markdown_path: str | os.PathLike[str], *,
                   quick: bool = False, only: list[str] | None = None,
                   work_dir: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Run the sections (all, or `only`), write JSON and Markdown, return the results.

    A section that fails is reported in meta.errors and the others still run; BenchError if
    every section failed.
    """
    json_file, md_file = Path(json_path), Path(markdown_path)
    json_file.parent.mkdir(parents=True, exist_ok=True)
    md_file.parent.mkdir(parents=True, exist_ok=True)
    # absolute: the Stack runs its processes in their run folder (a relative log path would land inside it)
    work = Path(work_dir).resolve() if work_dir else Path(
        tempfile.mkdtemp(prefix="bench-", dir=json_file.parent.resolve()))
    sections = [s for s in SECTIONS if not only or s in only]
    command = "vstb bench --json " + str(json_path) + " --markdown " + str(markdown_path)
    command += " --quick" if quick else ""
    command += "".join(f" --only {name}" for name in only or [])
    results: dict[str, Any] = {"meta": {
        "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "cpus": os.cpu_count(),
        "python": platform.python_version(), "quick": quick, "command": command, "work_dir": str(work),
        "errors": {}}}
    jobs: dict[str, Callable[[], dict[str, Any]]] = {
        "arcs": bench_arcs,
        "mcap": lambda: bench_mcap(work / "mcap", ticks=1000 if quick else 4000),
        "panic": lambda: bench_panic(work, samples=20 if quick else 100, stop_samples=3 if quick else 20),
        "gateway": lambda: bench_gateway(work, duration_s=3.0 if quick else 10.0),
        "tick": lambda: bench_tick(work, ticks=150 if quick else 800),
        "campaign": lambda: bench_campaign(work, quick=quick),
        "foxglove": lambda: _foxglove().bench_foxglove_view(work / "foxglove", ticks=200 if quick else 800),
        "montecarlo": lambda: bench_montecarlo(work, quick=quick),
    }
    for name in sections:
        print(f"vstb bench: {name} ...", flush=True)
        t0 = time.monotonic()
        try:
            results[name] = jobs[name]()
        except Exception as exc:  # one broken section must not hide the others' figures
            results["meta"]["errors"][name] = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
            print(f"vstb bench: {name} failed: {results['meta']['errors'][name]}", flush=True)
        else:
            print(f"vstb bench: {name} done in {time.monotonic() - t0:.1f} s", flush=True)
    json_file.write_text(json.dumps(results, indent=2, default=str) + "\n")
    md_file.write_text(to_markdown(results))
    if sections and all(name in results["meta"]["errors"] for name in sections):
        raise BenchError(f"every section failed: {results['meta']['errors']}")
    return results
