"""Where a lockstep tick's CPU goes: a campaign run under py-spy, split per process and per part.

    python -m benchmarks.profile --plant kinematic --only T3.3 --out out/profile

runs `vstb campaign` under `py-spy record --subprocesses --gil --format raw` (py-spy is a dev dependency,
pinned in pyproject.toml; sampling needs ptrace, i.e. root here), and beside it polls /proc for the
user+system CPU seconds of every process of the run. It then files each sampled stack under one part
of the tick (the first rule of its process that matches a frame) and divides by the ticks the
campaign ran, so the table reads in microseconds of CPU per tick and process:

- emulator (`vstb sim`): plant step, encode + send, receive + decode, IMU/VO, zenoh truth, ...;
- gateway (`vstb gateway`): receive + decode, model tick, encode + send, MCAP (the record calls on
  the tick's thread and the writer thread apart), zenoh telemetry, truth/verdicts recorded, ...;
- conductor (the campaign process): zenoh callbacks (telemetry, truth, events), its wait loop, ...

With `--gil` py-spy samples only the thread holding the GIL (its idle detection does not work in
this VM: threads blocked in select or a lock were sampled as busy). py-spy falls behind its rate on
a loaded machine, so samples give shares, not seconds: each process's Python-thread CPU, read from
/proc in a run of the same campaign without the profiler, is split by the share of samples in each
part; the native threads (zenoh's Rust runtime) are their own line. Start-up (imports, the plant's
build) is a part too, spread over the run's ticks.
A benchmark, not a test: it is never run by the suite.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

from benchmarks.errors import BenchError
from firmware_model.errors import finite_number

ROLE_PATTERNS = (("gateway", "vstb.cli gateway"), ("emulator", "vstb.cli sim"),
                 ("conductor", "vstb.cli campaign"))
"""A process's role by its command line."""

RULES: dict[str, list[tuple[str, tuple[str, ...]]]] = {
    "emulator": [
        ("start-up (imports, plant build)", ("_find_and_load", "build (vstb_sim/cli.py")),
        ("plant step", ("step (vstb_sim/kinematic.py", "step (vstb_sim/physics.py", "plant.py")),
        ("zenoh truth", ("_publish_truth", "vstb_sim/zenoh_io.py")),
        ("IMU / VO", ("_send_imu_and_vo", "accumulate (vstb_sim/sensors.py")),
        ("encode + send", ("_send (vstb_sim/emulator.py",)),
        ("receive + decode", ("_receive_until", "_on_frame (vstb_sim/emulator.py")),
        ("controller nodes, faults", ("vstb_sim/nodes.py", "vstb_sim/faults.py", "output (")),
    ],
    "gateway": [
        ("start-up (imports)", ("_find_and_load",)),
        ("MCAP writer thread", ("_run (logs/recorder.py",)),
        ("zenoh telemetry + events", ("publish_telemetry", "publish_event", "_publish (gateway/ground.py")),
        ("truth + verdicts in (record)", ("record_external", "_sample_handler")),
        ("zenoh requests (status, advance)", ("on_query", "_query_handler")),
        ("model tick", ("firmware_model/",)),
        ("MCAP record calls", ("logs/recorder.py", "logs/schemas.py")),
        ("encode + send", ("_send_setpoints", "_send_estop", "_send_hold_heartbeat",
                           "_send (gateway/tick.py")),
        ("telemetry build", ("_add_actuators", "_telemetry (gateway/tick.py", "_heartbeat_state")),
        ("IMU wait + receive", ("_wait_imu", "_poll_imu")),
        ("receive + decode", ("_on_frame", "recv (", "_recv_internal", "_fold")),
    ],
    "conductor": [
        ("start-up (imports)", ("_find_and_load",)),
        ("stack start / stop", ("gateway/stack.py",)),
        ("zenoh callbacks (telemetry, truth, events)", ("_on_telemetry", "_on_truth", "_on_event",
                                                        "procedures/client.py")),
        ("wait loop (conditions, pacing)", ("wait_until",)),
    ],
}
OTHER = "other"
NATIVE = "native threads (zenoh runtime)"


def role_of(cmdline: str) -> str | None:
    """'gateway', 'emulator', 'conductor' or None for a process command line."""
    for role, pattern in ROLE_PATTERNS:
        if pattern in cmdline:
            return role
    return None


def classify(role: str, frames: list[str]) -> str:
    """The part of the tick a sampled stack belongs to: the first rule of `role` naming one of its frames."""
    for part, markers in RULES.get(role, []):
        if any(marker in frame for frame in frames for marker in markers):
            return part
    return OTHER


_PROCESS_FRAME = re.compile(r'^process (\d+):"(.*)"$')


def parse_raw(path: Path) -> dict[int, tuple[str, Counter]]:
    """py-spy raw (collapsed) output -> {pid: (cmdline, Counter of stacks as frame tuples)}."""
    out: dict[int, tuple[str, Counter]] = {}
    for line in path.read_text(errors="replace").splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        frames = stack.split(";")
        # --subprocesses: a child's stack starts with its parents' process frames; the last one is its own
        depth = 0
        while depth < len(frames) and _PROCESS_FRAME.match(frames[depth]):
            depth += 1
        if depth == 0:
            continue
        match = _PROCESS_FRAME.match(frames[depth - 1])
        assert match is not None
        pid, cmdline = int(match.group(1)), match.group(2)
        entry = out.setdefault(pid, (cmdline, Counter()))
        entry[1][tuple(frames[depth:])] += int(count)
    return out


class CpuPoller:
    """Polls /proc for the CPU seconds (user + system) of the run's vstb processes, per thread kind: Python's
    threads (named "python*") and the native ones (zenoh's Rust runtime: tx-0, rx-0, acc-0, net-0, ...).
    Keeps the last value seen per thread, so a process's total survives its exit (less one interval)."""

    def __init__(self, interval_s: float = 0.1) -> None:
        self.interval_s = interval_s
        self.root_pid: int | None = None
        """Only processes descending from this one count (others' stacks share the machine); set it
        right after starting the run."""
        self._ours: dict[int, bool] = {}
        self.thread_cpu_s: dict[tuple[int, int], tuple[bool, float]] = {}
        """(pid, tid) -> (a Python thread, CPU seconds)."""
        self.cmdline: dict[int, str] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="profile-cpu-poller", daemon=True)
        self._clk_tck = os.sysconf("SC_CLK_TCK")

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._stop.is_set():
            for entry in os.scandir("/proc"):
                if entry.name.isdigit():
                    self._poll(int(entry.name))
            self._stop.wait(self.interval_s)

    def _descends(self, pid: int) -> bool:
        """True if `pid` is root_pid or one of its descendants (read from /proc/PID/stat's ppid)."""
        if self.root_pid is None:
            return False
        chain = []
        while pid > 1 and pid not in self._ours:
            if pid == self.root_pid:
                self._ours[pid] = True
                break
            chain.append(pid)
            try:
                with open(f"/proc/{pid}/stat") as f:
                    pid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                break
        ours = self._ours.get(pid, False)
        for p in chain:
            self._ours[p] = ours
        return ours

    def _poll(self, pid: int) -> None:
        try:
            if not self._descends(pid):
                return
            # read every time: a child seen between fork and exec still has its parent's command line
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
            if role_of(cmd) is None:
                return
            self.cmdline[pid] = cmd
            for task in os.scandir(f"/proc/{pid}/task"):
                with open(f"{task.path}/stat") as f:
                    text = f.read()
                comm = text[text.index("(") + 1:text.rindex(")")]
                fields = text.rsplit(")", 1)[1].split()
                cpu = (int(fields[11]) + int(fields[12])) / self._clk_tck
                self.thread_cpu_s[(pid, int(task.name))] = (comm.startswith("python"), cpu)
        except (OSError, IndexError, ValueError):
            return

    def by_role(self) -> dict[str, tuple[float, float]]:
        """{role: (Python threads' CPU s, native threads' CPU s)}."""
        out: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])
        for (pid, _tid), (is_python, cpu) in self.thread_cpu_s.items():
            role = role_of(self.cmdline.get(pid, ""))
            if role is not None:
                out[role][0 if is_python else 1] += cpu
        return {role: (v[0], v[1]) for role, v in out.items()}


_ENTRY_FRAMES = (("gateway", "(gateway/cli.py"), ("emulator", "(vstb_sim/cli.py"),
                 ("conductor", "(procedures/cli.py"))
"""A process's role by the subcommand its stacks run: py-spy names a child by the command line it saw
when it attached, which for a child caught between fork and exec is its parent's."""


def process_role(cmdline: str, stacks: Counter) -> str | None:
    """The role of a sampled process: by the subcommand module in its stacks, else by its command line."""
    for role, marker in _ENTRY_FRAMES:
        if any(marker in frame for frames in stacks for frame in frames):
            return role
    return role_of(cmdline)


def _stack_parts(samples: dict[int, tuple[str, Counter]]) -> dict[str, Counter]:
    """{role: Counter(part -> samples)} over every process of that role."""
    per_role: dict[str, Counter] = defaultdict(Counter)
    for _pid, (cmdline, stacks) in samples.items():
        role = process_role(cmdline, stacks)
        if role is None:
            continue
        for frames, count in stacks.items():
            per_role[role][classify(role, list(frames))] += count
    return per_role


def budget(samples: dict[int, tuple[str, Counter]], cpu: dict[str, tuple[float, float]], ticks: int,
           ) -> dict[str, dict[str, float]]:
    """{role: {part: us of CPU per tick}}: each process's Python-thread CPU (from /proc, a run without
    the profiler) split by the share of py-spy's samples in each part (a run under it), then NATIVE
    (its non-Python threads: zenoh's runtime) and the total."""
    per_role = _stack_parts(samples)
    table: dict[str, dict[str, float]] = {}
    for role in ("emulator", "gateway", "conductor"):
        python_s, native_s = cpu.get(role, (0.0, 0.0))
        counts = per_role[role]
        sampled = sum(counts.values()) or 1
        parts = {part: python_s * n / sampled / ticks * 1e6 for part, n in counts.most_common()}
        parts[NATIVE] = native_s / ticks * 1e6
        parts["total (/proc)"] = (python_s + native_s) / ticks * 1e6
        table[role] = {k: round(v, 1) for k, v in parts.items()}
    return table


def to_markdown(table: dict[str, dict[str, float]], meta: dict[str, Any]) -> str:
    lines = [f"`{meta['command']}`: {meta['ticks']} ticks ({meta['sim_s']} s sim; "
             f"{meta['clean_wall_s']} s wall without the profiler, {meta['wall_s']} s under it), "
             f"load average {meta['load_before']} before / {meta['load_after']} after, "
             f"py-spy --gil --nonblocking at {meta['rate_hz']:.0f} Hz", "",
             "| process | part | us CPU per tick |", "|---|---|---:|"]
    for role, parts in table.items():
        for part, us in parts.items():
            lines.append(f"| {role} | {part} | {us:,.0f} |")
    return "\n".join(lines) + "\n"


def _campaign(argv: list[str], out: Path) -> tuple[CpuPoller, float, dict[str, Any]]:
    """Run argv (a campaign, maybe under py-spy) with the /proc poller; (poller, wall s, report.json)."""
    poller = CpuPoller()
    t0 = time.monotonic()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    poller.root_pid = proc.pid
    poller.start()
    try:
        _out, err = proc.communicate(timeout=1800)
    finally:
        poller.stop()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    wall_s = time.monotonic() - t0
    report_path = out / "report.json"
    if not report_path.exists():
        raise BenchError(f"{' '.join(argv[:6])}...: no report (exit {proc.returncode}): {err[-500:]}")
    return poller, wall_s, json.loads(report_path.read_text())


def run_profile(out: Path, *, plant: str = "kinematic", only: str = "T3.3", rate_hz: float = 200.0,
                py_spy: str | None = None) -> dict[str, Any]:
    """Run the campaign subset without and then under py-spy; write stacks.txt, budget.json, budget.md."""
    from firmware_model.geometry import CONTROL_TICK_S

    spy = py_spy or shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not os.path.exists(spy):
        raise BenchError("py-spy not found: it is a dev dependency (pip install -e '.[dev]')")
    out.mkdir(parents=True, exist_ok=True)
    stacks = out / "stacks.txt"

    def campaign(folder: Path) -> list[str]:
        return [sys.executable, "-m", "vstb.cli", "campaign", "--plant", plant, "--only", only,
                "--out", str(folder)]

    load_before = os.getloadavg()[0]
    clean_dir = out / "campaign-clean"
    clean_cpu, clean_wall_s, clean_report = _campaign(campaign(clean_dir), clean_dir)
    argv = [spy, "record", "--subprocesses", "--gil", "--nonblocking", "--format", "raw",
            "--rate", str(int(rate_hz)), "--output", str(stacks), "--", *campaign(out / "campaign")]
    _cpu, wall_s, report = _campaign(argv, out / "campaign")
    if not stacks.exists():
        raise BenchError("py-spy wrote no profile (it needs ptrace: root)")
    ticks = max(1, round(report["sim_s"] / CONTROL_TICK_S))
    clean_ticks = max(1, round(clean_report["sim_s"] / CONTROL_TICK_S))
    table = budget(parse_raw(stacks), clean_cpu.by_role(), clean_ticks)
    meta = {"command": "vstb campaign " + " ".join(campaign(out)[4:8]), "ticks": ticks,
            "sim_s": report["sim_s"], "wall_s": round(wall_s, 1), "clean_wall_s": round(clean_wall_s, 1),
            "clean_ticks": clean_ticks, "summary": report["summary"],
            "clean_summary": clean_report["summary"], "rate_hz": rate_hz,
            "load_before": round(load_before, 2), "load_after": round(os.getloadavg()[0], 2),
            "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    result = {"meta": meta, "budget_us_per_tick": table}
    (out / "budget.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "budget.md").write_text(to_markdown(table, meta))
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.profile", description=__doc__.splitlines()[0])
    parser.add_argument("--plant", default="kinematic", choices=("kinematic", "physics"))
    parser.add_argument("--only", default="T3.3", help="campaign subset (as vstb campaign --only)")
    parser.add_argument("--out", default="out/profile", help="folder for stacks.txt, budget.json, budget.md")
    parser.add_argument("--rate", type=finite_number, default=200.0, help="py-spy samples per second")
    args = parser.parse_args(argv)
    result = run_profile(Path(args.out), plant=args.plant, only=args.only, rate_hz=args.rate)
    print(to_markdown(result["budget_us_per_tick"], result["meta"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
