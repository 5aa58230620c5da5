"""What the Foxglove view costs when a log closes (logs/foxglove_offline.py), per tick of the run.

The workload is a real gateway run in-process: `gateway.tick.Gateway` with the real model and recorder
against `ScriptedTestbed` on a virtual bus (every status, command, heartbeat and SYNC frame of a tick, the
IMU link's MAVLink, telemetry and poses), a NAV_GOAL then an ARC_TO so the scene has a goal and a waydisc.
The raw log is closed, then `derive_foxglove` writes its view; the figure is the derivation's wall time
per control tick of the run, beside two limits measured on the same file in the same run: one sequential
read of the raw MCAP (the floor of any post-processing that reads the log) and the control tick itself
(the ratio is the share of the run's testbed time that the derivation adds at close).
"""

from __future__ import annotations

import itertools
import os
import time
from pathlib import Path
from typing import Any

_channels = itertools.count()


def _raw_run(path: Path, ticks: int) -> int:
    """A gateway run of `ticks` lockstep ticks recorded to `path`; returns the ticks run."""
    import can

    from firmware_model.executive import MobilityModel
    from gateway.tick import Gateway
    from logs.foxglove_offline import contract_files
    from logs.recorder import Recorder
    from vstb_sim.standin.testbed import ScriptedTestbed
    from wire.imu_link import ImuReceiver
    from wire.ports import free_port

    channel = f"bench-foxglove-{os.getpid()}-{next(_channels)}"
    gw_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    tb_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    port = free_port()
    imu = ImuReceiver(port, keep_raw=True)
    recorder = Recorder(path)
    for name, media_type, data in contract_files():
        recorder.attach_at_close(name, media_type, data)
    gateway = Gateway(gw_bus, imu, MobilityModel(), recorder=recorder)
    testbed = ScriptedTestbed(tb_bus, port)
    gateway.start()
    try:
        testbed.step()
        gateway.submit("bench", "NAV_GOAL", {"x_m": 30.0, "y_m": 4.0})
        testbed.step()
        gateway.submit("bench", "ARC_TO", {"arc_length_m": 40.0, "waydisc_m": 0.5})
        for _ in range(ticks - 2):
            testbed.step()
        return gateway.stats.ticks
    finally:
        gateway.stop(send_stop=False)
        testbed.close()
        recorder.close()
        imu.close()
        gw_bus.shutdown()
        tb_bus.shutdown()


def bench_foxglove_view(work_dir: Path, *, ticks: int = 800) -> dict[str, Any]:
    """The close-time derivation of a `ticks`-tick run: seconds, ms per tick, against a bare read of the
    same raw MCAP and against the control tick."""
    from firmware_model.geometry import CONTROL_TICK_S
    from logs.export import _scan
    from logs.foxglove_offline import derive_foxglove

    work_dir.mkdir(parents=True, exist_ok=True)
    raw = work_dir / "foxglove-raw.mcap"
    ran = _raw_run(raw, ticks)
    load = round(os.getloadavg()[0], 2)
    read_start = time.perf_counter()
    records = 0

    def count(_topic: str | None, _message: object) -> None:
        nonlocal records
        records += 1

    _scan(raw, count)
    read_s = time.perf_counter() - read_start
    result = derive_foxglove(raw)
    per_tick_ms = result.seconds / ran * 1e3
    return {
        "ticks": ran,
        "raw_records": records,
        "raw_bytes": raw.stat().st_size,
        "derived_messages": sum(result.messages.values()),
        "derived_topics": len(result.messages),
        "derived_bytes": Path(result.path).stat().st_size,
        "derive_s": round(result.seconds, 3),
        "derive_per_tick_ms": round(per_tick_ms, 3),
        "bare_read_s": round(read_s, 3),
        "derive_over_bare_read": round(result.seconds / read_s, 2) if read_s else None,
        "tick_budget_ms": CONTROL_TICK_S * 1e3,
        "derive_over_tick": round(per_tick_ms / (CONTROL_TICK_S * 1e3), 4),
        "load_average": load,
    }


def table_rows(results: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """The bench table's rows for this section (none when it was not measured)."""
    f = results.get("foxglove")
    if not f:
        return []
    return [
        (f"Foxglove view at log close ({f['ticks']} ticks, {f['derived_messages']:,} messages on "
         f"{f['derived_topics']} topics), per tick of the run",
         f"{f['derive_per_tick_ms']:.2f} ms ({f['derive_s']:.1f} s)",
         f"bare read of the raw MCAP {f['bare_read_s']:.1f} s; control tick {f['tick_budget_ms']:.0f} ms",
         f"{f['derive_over_bare_read']} x the read; {f['derive_over_tick']:.3f} of the run's testbed time"),
    ]
