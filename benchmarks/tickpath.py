"""The critical path of one lockstep tick, read off the CAN wire by a passive listener (a benchmark).

A whole Stack (kinematic plant, lockstep, not paced) drives a long arc; a third bus on the same wire
records every frame with its kernel receive time (SO_TIMESTAMPNS on the udp_multicast socket, one
clock for every frame). Tick k then splits into four segments, back to back:

- `gateway_reaction`: SYNC(k) -> the first command of tick k (gateway: receive SYNC, wait for the
  announced IMU packet, build Sensors, the model tick, encode the first frame);
- `command_burst`: that first command -> GATEWAY_HEARTBEAT(TICK=k) (the gateway encodes and sends
  the other commands); SYNC(k) to here is the path the issue names, "SYNC(k) sent to the emulator
  receiving every command of tick k" (`sync_to_heartbeat`);
- `emulator_step`: GATEWAY_HEARTBEAT(k) -> the first frame of tick k+1 (the emulator takes the
  commands, steps the controllers and the plant, sends IMU/VO, encodes its first status frame);
- `status_burst`: that first frame -> SYNC(k+1) (the emulator's status burst).

On the namespace wire a tick's commands and the emulator's status frames each go as one burst datagram
(docs/wire.md, "Bursts"), whose frames share its receive time: `command_burst` and `status_burst` are then
~0 and the other two segments hold the whole tick. On SocketCAN every frame is a datagram of its own.

Their sum is the wall time of one tick. The gateway's telemetry, MCAP and zenoh work after the
heartbeat runs beside `emulator_step` (two processes, two cores), not on the path, unless the
machine has no core to spare. The listener costs the senders one more multicast copy per frame.

    python -m benchmarks.tickpath [TICKS]     # JSON
"""

from __future__ import annotations

import json
import math
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any

from benchmarks.errors import BenchError
from benchmarks.gateway import percentile
from wire.codec import Codec

SEGMENTS = ("gateway_reaction", "command_burst", "emulator_step", "status_burst")
ARC = {"arc_length_m": 20.0, "delta_heading_rad": 0.3}
"""A long, gentle arc: the model is busy (a command runs) for every measured tick."""


def _gateway_ids(codec: Codec) -> tuple[set[int], set[int], int, int]:
    """(ids the gateway sends, its command ids with TICK, SYNC id, GATEWAY_HEARTBEAT id) from the DBC."""
    sent = {m.frame_id for m in codec.database.messages if "GATEWAY" in (m.senders or [])}
    commands = {m.frame_id for m in codec.database.messages
                if m.frame_id in sent and any(s.name == "TICK" for s in m.signals)
                and m.name != "GATEWAY_HEARTBEAT"}
    return sent, commands, codec.frame_id("SYNC"), codec.frame_id("GATEWAY_HEARTBEAT")


def split_ticks(frames: list[tuple[float, Any]], codec: Codec) -> dict[str, list[float]]:
    """Per complete tick, the four segments (s) from (kernel timestamp, can.Message) in wire order."""
    from wire.codec import GATEWAY_STATE

    gateway_sent, commands, sync_id, heartbeat_id = _gateway_ids(codec)
    out: dict[str, list[float]] = {name: [] for name in SEGMENTS}
    sync_t = first_cmd_t = heartbeat_t = first_status_t = None
    tick = None
    for t, msg in frames:
        fid = msg.arbitration_id
        if fid == sync_id:
            d = codec.decode(msg)
            if d is None:
                continue
            if None not in (sync_t, first_cmd_t, heartbeat_t, first_status_t):
                out["gateway_reaction"].append(first_cmd_t - sync_t)
                out["command_burst"].append(heartbeat_t - first_cmd_t)
                out["emulator_step"].append(first_status_t - heartbeat_t)
                out["status_burst"].append(t - first_status_t)
            sync_t, tick = t, int(d.signals["TICK"])
            first_cmd_t = heartbeat_t = first_status_t = None
        elif sync_t is None:
            continue
        elif fid in commands and first_cmd_t is None:
            d = codec.decode(msg)
            if d is not None and int(d.signals["TICK"]) == tick:
                first_cmd_t = t
        elif fid == heartbeat_id and heartbeat_t is None:
            d = codec.decode(msg)
            final = d is not None and d.signals["STATE"] != GATEWAY_STATE["hold"]
            if final and d is not None and int(d.signals["TICK"]) == tick:
                heartbeat_t = t
        elif fid not in gateway_sent and heartbeat_t is not None and first_status_t is None:
            first_status_t = t
    return out


def bench_tick_path(work_dir: Path, *, ticks: int = 400) -> dict[str, Any]:
    """Run a Stack driving an arc, listen to `ticks` ticks, and give each segment's p50/p99 (ms)."""
    from gateway.stack import Stack
    from procedures.client import GroundClient
    from wire.transport import open_bus

    codec = Codec()
    frames: list[tuple[float, Any]] = []
    with Stack(plant="kinematic", terrain="flat", run_dir=work_dir / "tickpath") as stack:
        bus = open_bus(stack.can_spec)
        stop = threading.Event()

        def listen() -> None:
            while not stop.is_set():
                msg = bus.recv(timeout=0.05)
                if msg is not None:
                    frames.append((msg.timestamp, msg))

        client = GroundClient(stack.zenoh_port, "bench-tickpath")
        thread = threading.Thread(target=listen, name="bench-tickpath-listener", daemon=True)
        try:
            granted = client.take_authority()
            if granted.status != "granted":
                raise BenchError(f"tick path: authority refused: {granted}")
            reply = client.command("ARC", ARC)
            if not reply.accepted:
                raise BenchError(f"tick path: ARC refused: {reply}")
            time.sleep(0.5)  # the arc is under way
            thread.start()
            sync_id = codec.frame_id("SYNC")
            deadline = time.monotonic() + 120.0
            while sum(1 for _, m in frames if m.arbitration_id == sync_id) <= ticks + 1:
                if time.monotonic() > deadline:
                    raise BenchError(f"tick path: fewer than {ticks} SYNCs in 120 s")
                time.sleep(0.05)
            active = client.status().get("active")
        finally:
            stop.set()
            if thread.is_alive():
                thread.join()
            client.close()
            bus.shutdown()
    segments = split_ticks(frames, codec)
    n = len(segments["gateway_reaction"])
    if n < ticks // 2:
        raise BenchError(f"tick path: only {n} complete ticks of {ticks} seen on the wire")
    totals = [sum(parts) for parts in zip(*(segments[s] for s in SEGMENTS), strict=True)]
    to_heartbeat = [a + b for a, b in zip(segments["gateway_reaction"], segments["command_burst"],
                                          strict=True)]
    result: dict[str, Any] = {"ticks": n, "arc_running_at_end": bool(active)}
    for name, values in (*((s, segments[s]) for s in SEGMENTS), ("sync_to_heartbeat", to_heartbeat),
                         ("tick_total", totals)):
        result[f"{name}_p50_ms"] = round(percentile(values, 50) * 1e3, 3)
        result[f"{name}_p99_ms"] = round(percentile(values, 99) * 1e3, 3)
        result[f"{name}_mean_ms"] = round(statistics.fmean(values) * 1e3, 3) if values else math.nan
    result["rtf_from_mean_tick"] = round(0.125 / (result["tick_total_mean_ms"] / 1e3), 2)
    return result


def main() -> int:
    import tempfile

    ticks = int(sys.argv[1]) if len(sys.argv) > 1 else 400
    work = Path(tempfile.mkdtemp(prefix="bench-tickpath-"))
    print(json.dumps(bench_tick_path(work, ticks=ticks), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
