"""Gateway measurements (not tests): bus saturation, tick and panic latency.

The load generator is the scripted testbed (vstb_sim.standin.testbed.ScriptedTestbed).

    from benchmarks.gateway import bench_saturated_bus, bench_panic_latency
    bench_saturated_bus(duration_s=10, frames_per_s=8000)   # frames lost to MCAP, tick latency
    bench_panic_latency(samples=100)                        # zenoh panic request -> ESTOP on the bus

Both start the real `vstb gateway` process with `Stack(start_sim=False)` over udp_multicast in a
private namespace (or vcan0), so they need root; they return plain dicts of numbers.
"""

from __future__ import annotations

import contextlib
import json
import math
import statistics
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from typing import Any

from firmware_model.geometry import CONTROL_TICK_S, STEERED, WHEELS
from vstb_sim.standin.testbed import ScriptedTestbed
from wire.codec import ESTOP_SOURCE, NODE_STATE, Codec
from wire.keys import DEFAULT_KEYS as KEYS

BUSY_LOOP = ("import time\n"
             "end = time.monotonic() + {duration_s!r}\n"
             "while time.monotonic() < end:\n"
             "    pass\n")
"""A CPU-bound process that stops by itself after duration_s (wall)."""


@contextlib.contextmanager
def busy_load(processes: int, duration_s: float) -> Iterator[list[int]]:
    """`processes` busy-loop processes (each stops by itself after `duration_s`); yields their PIDs and
    ends any still running, by its own PID, on the way out (also on failure)."""
    procs = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP.format(duration_s=float(duration_s))])
             for _ in range(processes)]
    try:
        yield [p.pid for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()


def percentile(values: list[float], q: float) -> float:
    """The q-th percentile (0..100) by nearest rank; NaN for no values."""
    if not values:
        return math.nan
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q / 100.0 * len(ordered)) - 1))]


def _filler_names(codec: Codec) -> list[str]:
    """Node heartbeats: valid frames that load the bus without changing what the model sees."""
    return [name for name in codec.message_names if name.startswith("HEARTBEAT_")]


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds used so far by process `pid` (from /proc; NaN where unreadable)."""
    import os

    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return math.nan


def _loadavg() -> float:
    import os

    return round(os.getloadavg()[0], 2)


def _gateway_counters(zenoh_port: int) -> dict[str, Any]:
    """The gateway's own counters from vstb/status (its tick latency is SYNC read -> heartbeat sent)."""
    from wire.zenoh_config import open_session

    session = open_session(connect_port=zenoh_port)
    try:
        for reply in session.get(KEYS.status, payload="{}", timeout=5.0):
            if reply.ok is not None:
                return dict(json.loads(reply.ok.payload.to_string()).get("gateway", {}))
        return {}
    finally:
        session.close()


def bench_saturated_bus(duration_s: float = 10.0, frames_per_s: float = 8000.0,
                        run_dir: str | None = None, busy_processes: int = 0) -> dict[str, Any]:
    """Load the bus at `frames_per_s` (testbed ticks at 8 Hz wall + node heartbeats as filler)
    against a real gateway process; count frames missing from its MCAP and the tick latency.
    `busy_processes` CPU-bound processes run beside it for the load's duration (a starved gateway)."""
    from gateway.stack import Stack
    from logs.review import read_log
    from wire.transport import open_bus

    sent: Counter = Counter()
    codec = Codec()
    with Stack(start_sim=False, clock="lockstep", run_dir=run_dir,
               gateway_args=["--silence", "5"]) as stack:
        bus = open_bus(stack.can_spec)
        testbed = ScriptedTestbed(bus, stack.imu_port, heartbeat_timeout_s=0.1, codec=codec)
        stop = threading.Event()
        filler = [codec.encode(name, {"STATE": NODE_STATE["operational"], "COUNTER": 0})
                  for name in _filler_names(codec)]
        tick_frames = len(WHEELS) + len(STEERED) + 3
        filler_per_s = max(0.0, frames_per_s - tick_frames / CONTROL_TICK_S)

        def fill() -> None:
            start = time.perf_counter()
            n = 0
            while not stop.is_set():
                due = int((time.perf_counter() - start) * filler_per_s)
                while n < due:
                    msg = filler[n % len(filler)]
                    bus.send(msg)
                    sent[msg.arbitration_id] += 1
                    n += 1
                time.sleep(0.002)

        original_send = testbed._send

        def counting_send(name: str, signals: dict[str, float | int]) -> None:
            original_send(name, signals)
            sent[codec.frame_id(name)] += 1

        testbed._send = counting_send  # type: ignore[method-assign]
        thread = threading.Thread(target=fill, name="bench-filler", daemon=True)
        gateway_pid = stack.pids["gateway"]
        load_before = _loadavg()
        with busy_load(busy_processes, duration_s + 2.0):
            cpu0 = _cpu_s(gateway_pid)
            t0 = time.perf_counter()
            thread.start()
            next_tick = t0
            while time.perf_counter() - t0 < duration_s:
                testbed.step()
                next_tick += CONTROL_TICK_S
                time.sleep(max(0.0, next_tick - time.perf_counter()))
            stop.set()
            thread.join()
            elapsed = time.perf_counter() - t0
            gateway_cpu = _cpu_s(gateway_pid) - cpu0
        time.sleep(0.5)  # let the gateway take the last frames off the socket
        internal = _gateway_counters(stack.zenoh_port)
        latencies = testbed.tick_latencies_s()
        missed = testbed.missed_heartbeats
        testbed.close()
        bus.shutdown()
        log_path = stack.log_path
    data = read_log(log_path)
    lost = {f"0x{i:03X}": n - data.frames_rx[i] for i, n in sent.items() if data.frames_rx[i] < n}
    return {
        "duration_s": round(elapsed, 3),
        "frames_sent": sum(sent.values()),
        "frames_per_s": round(sum(sent.values()) / elapsed, 1),
        "frames_recorded_rx": sum(data.frames_rx.values()),
        "frames_lost": sum(lost.values()),
        "frames_lost_by_id": lost,
        "ticks": len(latencies) + missed,
        "missed_heartbeats": missed,
        "tick_latency_p50_ms": round(percentile(latencies, 50) * 1e3, 3),
        "tick_latency_p99_ms": round(percentile(latencies, 99) * 1e3, 3),
        "tick_latency_mean_ms": round(statistics.fmean(latencies) * 1e3, 3) if latencies else math.nan,
        "gateway_cpu_fraction": round(gateway_cpu / elapsed, 3),
        "busy_processes": busy_processes,
        "load_average_before": load_before,
        "gateway_tick_p50_ms": internal.get("tick_latency_p50_ms"),
        "gateway_tick_p99_ms": internal.get("tick_latency_p99_ms"),
        "recorder_dropped": internal.get("recorder_dropped"),
        "log": str(log_path),
        "log_truncated": data.truncated,
    }


def bench_panic_latency(samples: int = 100, run_dir: str | None = None) -> dict[str, Any]:
    """Zenoh panic request -> ESTOP on the bus, measured by one clock in this process (wall ms)."""
    from gateway.stack import Stack
    from wire.transport import open_bus
    from wire.zenoh_config import open_session

    codec = Codec()
    estop_id = codec.frame_id("ESTOP")
    with Stack(start_sim=False, run_dir=run_dir) as stack:
        bus = open_bus(stack.can_spec)
        session = open_session(connect_port=stack.zenoh_port)
        seen = threading.Event()
        arrived: list[float] = []
        stop = threading.Event()

        def listen() -> None:
            while not stop.is_set():
                msg = bus.recv(timeout=0.05)
                t = time.perf_counter()
                if msg is None or msg.arbitration_id != estop_id:
                    continue
                d = codec.decode(msg)
                if d is not None and d.signals["SOURCE"] == ESTOP_SOURCE["panic_request"]:
                    arrived.append(t)
                    seen.set()

        thread = threading.Thread(target=listen, name="bench-estop-listener", daemon=True)
        thread.start()
        latencies: list[float] = []
        reply_latencies: list[float] = []
        try:
            list(session.get(KEYS.panic, payload=json.dumps({"client": "bench", "source": "warmup"}),
                             timeout=5.0))
            for _ in range(3):
                list(session.get(KEYS.status, payload="{}", timeout=5.0))
            seen.wait(2.0)
            for i in range(samples):
                seen.clear()
                arrived.clear()
                t0 = time.perf_counter()
                replies = list(session.get(KEYS.panic, payload=json.dumps(
                    {"client": "bench", "source": f"sample {i}"}), timeout=5.0))
                t_reply = time.perf_counter()
                if seen.wait(2.0) and arrived and replies:
                    latencies.append(arrived[0] - t0)
                    reply_latencies.append(t_reply - t0)
                time.sleep(0.01)
        finally:
            stop.set()
            thread.join()
            session.close()
            bus.shutdown()
    return {
        "samples": samples,
        "estops_seen": len(latencies),
        "panic_to_estop_p50_ms": round(percentile(latencies, 50) * 1e3, 3),
        "panic_to_estop_p99_ms": round(percentile(latencies, 99) * 1e3, 3),
        "panic_reply_p50_ms": round(percentile(reply_latencies, 50) * 1e3, 3),
        "panic_reply_p99_ms": round(percentile(reply_latencies, 99) * 1e3, 3),
    }


def main() -> int:
    """`python -m benchmarks.gateway [DURATION_S] [FRAMES_PER_S] [PANIC_SAMPLES]`: both results as JSON."""
    import sys

    duration_s = float(sys.argv[1]) if len(sys.argv) > 1 else 10.0
    frames_per_s = float(sys.argv[2]) if len(sys.argv) > 2 else 8000.0
    samples = int(sys.argv[3]) if len(sys.argv) > 3 else 100
    print(json.dumps({"saturated_bus": bench_saturated_bus(duration_s, frames_per_s),
                      "panic": bench_panic_latency(samples)}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
