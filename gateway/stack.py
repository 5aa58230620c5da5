"""`Stack`: the emulator and the gateway as two processes over the transport, cleaned up always.

    with Stack(plant="kinematic", seed=1) as stack:
        client = GroundClient(stack.zenoh_port, "tc")
        ...
    # both processes stopped by PID, the namespace deleted, stack.log_path closed with its summary

The transport is chosen like `--can auto`, except that a requested `netns` always wins: udp_multicast in
that namespace; else socketcan:vcan0 where it exists, else udp_multicast in a private namespace the
Stack creates and deletes, else it refuses
(virtual buses do not cross processes). Ports are free ones on 127.0.0.1. The gateway starts first
(it is the zenoh router and binds the IMU port), then the emulator; each must print its ready line
(`vstb gateway ready ...`, `vstb sim ready ...`) within `start_timeout_s`, otherwise StackError names
the process and shows the tail of its stderr. Output goes to files in `run_dir`.

No orphans: every child is started from one long-lived spawner thread with PARENT_PID_ENV set, and
`vstb.lifeline` in the child asks the kernel for SIGTERM when that thread (so this process) dies
(PR_SET_PDEATHSIG follows the creating thread, hence the one spawner) and watches its parent PID as
well. `stop_all_stacks()` stops every Stack still running in this process and refuses new ones: the
conductor's commands call it on SIGINT/SIGTERM (procedures.interrupt).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import IO

from gateway.errors import GatewayError

GATEWAY_READY = "vstb gateway ready"
SIM_READY = "vstb sim ready"
DEFAULT_START_TIMEOUT_S = 60.0
DEFAULT_STOP_TIMEOUT_S = 15.0
PARENT_PID_ENV = "VSTB_PARENT_PID"
"""Set in every child's environment to the PID that started it: the child ends when that PID is gone."""


class StackError(GatewayError, RuntimeError):
    """The stack could not start (or a process died); the message names the process and why."""


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 that is free now (TCP by default, SOCK_DGRAM for UDP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


_spawner = ThreadPoolExecutor(max_workers=1, thread_name_prefix="stack-spawner")
"""Every child is forked by this one thread, which lives as long as the process: a child's
PR_SET_PDEATHSIG fires when the thread that forked it ends, so forking from a campaign worker or a
thread pool would kill the child when that thread ends, not when the process does."""

_registry_lock = threading.Lock()
_live_stacks: set[Stack] = set()
_refusing: str | None = None  # why no new process may start (set by stop_all_stacks)


def _spawn(name: str, argv: list[str], **popen_kwargs: object) -> subprocess.Popen[bytes]:
    """Popen on the spawner thread; StackError once stop_all_stacks() has run."""

    def start() -> subprocess.Popen[bytes]:
        with _registry_lock:
            if _refusing is not None:
                raise StackError(f"not starting vstb {name}: {_refusing}")
            return subprocess.Popen(argv, **popen_kwargs)  # type: ignore[call-overload,no-any-return]

    return _spawner.submit(start).result()


def live_stacks() -> list[Stack]:
    """The Stacks of this process that were started and not yet stopped."""
    with _registry_lock:
        return list(_live_stacks)


def stop_all_stacks(reason: str = "every stack is being stopped") -> int:
    """Refuse new processes from now on (StackError naming `reason`), then stop every live Stack at
    once (each by PID, SIGKILL fallback, namespace deleted); how many there were."""
    global _refusing
    with _registry_lock:
        _refusing = reason
        stacks = list(_live_stacks)
    threads = [threading.Thread(target=stack.stop, name="stop-all-stacks", daemon=True) for stack in stacks]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=2 * DEFAULT_STOP_TIMEOUT_S + 10.0)
    return len(stacks)


def allow_new_stacks() -> None:
    """Undo stop_all_stacks()'s refusal (tests, or a process that goes on after an interrupt)."""
    global _refusing
    with _registry_lock:
        _refusing = None


class _Process:
    """One child process: stdout read line by line into a file (and watched for the ready line)."""

    def __init__(self, name: str, argv: list[str], run_dir: Path, env: dict[str, str]) -> None:
        self.name = name
        self.argv = argv
        self.stdout_path = run_dir / f"{name}.stdout.log"
        self.stderr_path = run_dir / f"{name}.stderr.log"
        self._stderr: IO[bytes] = open(self.stderr_path, "wb")  # noqa: SIM115 - closed in close()
        try:
            self.proc = _spawn(name, argv, stdout=subprocess.PIPE, stderr=self._stderr,
                               stdin=subprocess.DEVNULL, env=env, cwd=str(run_dir))
        except BaseException:
            self._stderr.close()
            raise
        self.ready_line: str | None = None
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, name=f"stack-{name}-stdout", daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _read(self) -> None:
        assert self.proc.stdout is not None
        with open(self.stdout_path, "w") as out:
            for raw in self.proc.stdout:
                line = raw.decode(errors="replace").rstrip("\n")
                out.write(line + "\n")
                out.flush()
                if self.ready_line is None and line.startswith(f"vstb {self.name} ready"):
                    self.ready_line = line
                    self._ready.set()
        self.proc.stdout.close()  # here: closing it from another thread would wait for this read's lock
        self._ready.set()  # EOF: the process ended (ready_line stays None if it never got there)

    def stderr_tail(self, lines: int = 15) -> str:
        try:
            text = self.stderr_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def wait_ready(self, timeout_s: float) -> str:
        if not self._ready.wait(timeout_s) or self.ready_line is None:
            try:  # stdout closed: the process is ending, give it a moment to be reaped
                code = self.proc.wait(timeout=5.0) if self._ready.is_set() else self.proc.poll()
            except subprocess.TimeoutExpired:
                code = None
            state = (f"exited with status {code}" if code is not None
                     else f"still running after {timeout_s:.0f} s")
            tail = self.stderr_tail()
            raise StackError(
                f"vstb {self.name} (pid {self.pid}) did not print 'vstb {self.name} ready': {state}; "
                f"command: {' '.join(self.argv)}\n--- stderr tail ({self.stderr_path}) ---\n{tail}"
            )
        return self.ready_line

    def stop(self, sig: int, timeout_s: float) -> int | None:
        """Send `sig` to this PID, wait, then SIGKILL if it is still alive; the exit status."""
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(sig)
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout_s)
            except ProcessLookupError:
                pass
        self._reader.join(timeout=5.0)
        return self.proc.returncode

    def close(self) -> None:
        """Close the stderr file; the stdout pipe too unless its reader still holds it (it closes it at
        EOF: closing it under a blocked read would wait for the read)."""
        if self.proc.stdout is not None and not self._reader.is_alive():
            self.proc.stdout.close()
        self._stderr.close()


class Stack:
    """Start `vstb gateway` and `vstb sim` as subprocesses; always stop both and delete the namespace.

    Options: `plant` (kinematic|physics), `terrain`, `seed`, `clock` (lockstep|realtime),
    `start_pose` (x, y, heading: given to the emulator and to the gateway's estimate), `obstacles`
    ((x, y, r) each), `faults` (emulator --fault specs), `cable_length_m`, `anchor` ((x, y)),
    `sim_args` / `gateway_args` (any other arguments, e.g. ["--silence", "2"]), `authority_timeout_s`,
    `log_dir` (where the MCAP goes; default run_dir), `run_dir` (default a new temp folder),
    `can` (a concrete bus spec to use instead of choosing), `netns` (an existing namespace to use:
    the caller owns it), `start_sim` (False starts the gateway only; call `start_sim()` later).
    """

    def __init__(
        self,
        *,
        plant: str = "kinematic",
        terrain: str | None = None,
        seed: int = 0,
        clock: str = "lockstep",
        sim_args: Sequence[str] = (),
        gateway_args: Sequence[str] = (),
        start_pose: tuple[float, float, float] | None = None,
        obstacles: Sequence[tuple[float, float, float]] = (),
        faults: Sequence[str] = (),
        cable_length_m: float | None = None,
        anchor: tuple[float, float] | None = None,
        authority_timeout_s: float | None = None,
        log_dir: str | os.PathLike[str] | None = None,
        run_dir: str | os.PathLike[str] | None = None,
        can: str | None = None,
        netns: str | None = None,
        start_sim: bool = True,
        start_timeout_s: float = DEFAULT_START_TIMEOUT_S,
        stop_timeout_s: float = DEFAULT_STOP_TIMEOUT_S,
        auth: str | os.PathLike[str] | None = None,
        rig: str | None = None,
    ) -> None:
        if plant not in ("kinematic", "physics"):
            raise StackError(f"plant must be 'kinematic' or 'physics', got {plant!r}")
        if clock not in ("lockstep", "realtime"):
            raise StackError(f"clock must be 'lockstep' or 'realtime', got {clock!r}")
        self.plant, self.terrain, self.seed, self.clock = plant, terrain, seed, clock
        self.sim_args = [str(a) for a in sim_args]
        self.gateway_args = [str(a) for a in gateway_args]
        if start_pose is not None:
            if len(start_pose) != 3:
                raise StackError(f"start_pose must be (x_m, y_m, heading_rad), got {start_pose!r}")
            pose = ",".join(repr(float(v)) for v in start_pose)
            # one token (--start=...): a value starting with '-' would otherwise read as an option
            self.sim_args.append(f"--start={pose}")
            self.gateway_args.append(f"--start={pose}")  # the onboard estimate starts where the rover is
        for obstacle in obstacles:
            if len(obstacle) != 3:
                raise StackError(f"an obstacle is (x_m, y_m, radius_m), got {obstacle!r}")
            self.sim_args.append("--obstacle=" + ",".join(repr(float(v)) for v in obstacle))
        for fault in faults:
            self.sim_args.append(f"--fault={fault}")
        if cable_length_m is not None:
            self.sim_args.append(f"--cable-length={float(cable_length_m)!r}")
        if anchor is not None:
            if len(anchor) != 2:
                raise StackError(f"anchor must be (x_m, y_m), got {anchor!r}")
            self.sim_args.append("--anchor=" + ",".join(repr(float(v)) for v in anchor))
        self.authority_timeout_s = authority_timeout_s
        # zenoh sign-in (--auth, wire.zenoh_auth) and the rig's key segment (--rig, wire.keys)
        self.auth = str(Path(auth).resolve()) if auth is not None else None
        self.rig = rig
        for flag, value in (("--auth", self.auth), ("--rig", rig)):
            if value is not None:
                self.gateway_args.append(f"{flag}={value}")
                self.sim_args.append(f"{flag}={value}")
        # Absolute, because the children run with cwd=run_dir: a relative log dir would nest in itself.
        run_dir = run_dir if run_dir is not None else tempfile.mkdtemp(prefix="vstb-run-")
        self.run_dir = Path(run_dir).resolve()
        self.log_dir = Path(log_dir).resolve() if log_dir is not None else self.run_dir
        self._can_request = can
        self._netns_request = netns
        self._start_sim_now = start_sim
        self.start_timeout_s = start_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.can_spec = ""
        self.netns: str | None = None
        self.zenoh_port = 0
        self.imu_port = 0
        self.log_path: Path | None = None
        self.gateway: _Process | None = None
        self.sim: _Process | None = None
        self._namespace = None  # wire.netns.PrivateNamespace when this Stack created it
        # stop() may come from a worker and from stop_all_stacks() at once; start's steps that create
        # something (the namespace, a process) hold it too, so a stop in between cannot miss one
        self._stop_lock = threading.Lock()
        self._stopped = False

    # ---- start ----------------------------------------------------------------------------------

    def _choose_transport(self) -> None:
        from wire.netns import PrivateNamespace, namespaces_supported
        from wire.transport import DEFAULT_GROUP, BusSpecError, parse_spec, vcan0_present

        if self._can_request:
            self.can_spec = self._can_request
            try:
                interface = "auto" if self.can_spec == "auto" else parse_spec(self.can_spec).interface
            except BusSpecError as exc:
                raise StackError(f"--can {self.can_spec}: {exc}") from exc
            if interface == "virtual":
                raise StackError(f"--can {self.can_spec}: a virtual bus does not cross processes; "
                                 "use socketcan:vcan0 or udp_multicast in a namespace")
            return
        if self._netns_request:  # a requested namespace wins over vcan0: the caller asked for that wire
            self.netns = self._netns_request
        elif vcan0_present():
            self.can_spec = "socketcan:vcan0"
            return
        else:
            ok, reason = namespaces_supported()
            if not ok:
                raise StackError(f"no CAN transport between processes here: no vcan0, and {reason}")
            self._namespace = PrivateNamespace().create()
            self.netns = self._namespace.name
        self.can_spec = f"udp_multicast:{DEFAULT_GROUP}@{self.netns}"

    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        env[PARENT_PID_ENV] = str(os.getpid())
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        return env

    def start(self) -> Stack:
        """Choose the transport, start the gateway, then the emulator; StackError on any failure."""
        with _registry_lock:
            if _refusing is not None:
                raise StackError(f"not starting a stack: {_refusing}")
            _live_stacks.add(self)  # before anything is created, so stop_all_stacks() sees it
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            with self._creating():
                self._choose_transport()
            self.zenoh_port = free_port()
            self.imu_port = free_port(socket.SOCK_DGRAM)
            argv = [sys.executable, "-m", "vstb.cli", "gateway", "--can", self.can_spec,
                    "--imu", f"udp:127.0.0.1:{self.imu_port}", "--zenoh", str(self.zenoh_port),
                    "--log", str(self.log_dir), "--clock", self.clock]
            argv += self.gateway_args
            if self.authority_timeout_s is not None:  # after gateway_args: the explicit bound wins
                argv += ["--authority-timeout", str(self.authority_timeout_s)]
            with self._creating():
                self.gateway = _Process("gateway", argv, self.run_dir, self._env())
            ready = self.gateway.wait_ready(self.start_timeout_s)
            fields = dict(part.split("=", 1) for part in ready.split() if "=" in part)
            if "log" not in fields:
                raise StackError(f"vstb gateway ready line has no log=PATH: {ready!r}")
            self.log_path = Path(fields["log"])
            if self._start_sim_now:
                self.start_sim()
        except BaseException:
            self.stop()
            raise
        return self

    def start_sim(self) -> None:
        """Start the emulator (when the Stack was made with start_sim=False)."""
        if self.sim is not None:
            raise StackError("the emulator is already started")
        argv = [sys.executable, "-m", "vstb.cli", "sim", "--can", self.can_spec,
                "--imu", f"udp:127.0.0.1:{self.imu_port}", "--zenoh", str(self.zenoh_port),
                "--clock", self.clock, "--plant", self.plant, "--seed", str(self.seed)]
        if self.terrain is not None:
            argv += ["--terrain", self.terrain]
        with self._creating():
            self.sim = _Process("sim", argv + self.sim_args, self.run_dir, self._env())
        self.sim.wait_ready(self.start_timeout_s)

    @contextlib.contextmanager
    def _creating(self) -> Iterator[None]:
        """Hold the stop lock while creating a namespace or a process; StackError once stopped."""
        with self._stop_lock:
            if self._stopped:
                raise StackError("the stack was stopped while it was starting")
            yield

    # ---- control --------------------------------------------------------------------------------

    @property
    def pids(self) -> dict[str, int]:
        """PIDs of the processes this Stack started."""
        out = {}
        if self.gateway is not None:
            out["gateway"] = self.gateway.pid
        if self.sim is not None:
            out["sim"] = self.sim.pid
        return out

    def kill_gateway(self, sig: int = signal.SIGKILL) -> int | None:
        """Signal the gateway by PID and wait for it; its exit status (negative: the signal)."""
        if self.gateway is None:
            raise StackError("no gateway was started")
        return self.gateway.stop(sig, self.stop_timeout_s)

    def kill_sim(self, sig: int = signal.SIGKILL) -> int | None:
        """Signal the emulator by PID and wait for it; its exit status."""
        if self.sim is None:
            raise StackError("no emulator was started")
        return self.sim.stop(sig, self.stop_timeout_s)

    def restart_sim(self, sig: int = signal.SIGKILL) -> None:
        """Stop the emulator (if it still runs) and start a new one with the same arguments: the
        testbed rebooting under the gateway (tick and sim time from zero)."""
        if self.sim is not None:
            try:
                self.sim.stop(sig, self.stop_timeout_s)
            finally:
                self.sim.close()
            self.sim = None
        self.start_sim()

    def alive(self) -> dict[str, bool]:
        """Which of the processes are still running."""
        return {name: p.proc.poll() is None for name, p in (("gateway", self.gateway), ("sim", self.sim))
                if p is not None}

    # ---- stop -----------------------------------------------------------------------------------

    def stop(self) -> dict[str, int | None]:
        """Stop the emulator (SIGTERM), then the gateway (SIGINT: the MCAP closes with its summary),
        each by PID with a SIGKILL fallback; delete the namespace if this Stack made it.

        The stopping runs on a thread of its own, which a signal's exception cannot reach: a SIGINT or
        SIGTERM that arrives meanwhile (procedures.interrupt raises in the main thread) is raised here
        once the stop is complete, so a stack is never left half-stopped (the gateway running, its
        namespace kept) by the interrupt that was stopping it. The SIGKILL fallbacks bound the wait."""
        codes: dict[str, int | None] = {}
        done = threading.Event()  # not Thread.join: one interrupted by a signal marks the thread ended

        def stop_now() -> None:
            try:
                codes.update(self._stop_now())
            finally:
                done.set()

        threading.Thread(target=stop_now, name="stack-stop", daemon=True).start()
        interrupted: BaseException | None = None
        while not done.is_set():
            try:
                done.wait()
            except BaseException as exc:  # noqa: BLE001 - a signal's exception: finish the stop first
                interrupted = interrupted or exc
        if interrupted is not None:
            raise interrupted
        return codes

    def _stop_now(self) -> dict[str, int | None]:
        codes: dict[str, int | None] = {}
        with self._stop_lock:
            self._stopped = True
            try:
                for name, proc, sig in (("sim", self.sim, signal.SIGTERM),
                                        ("gateway", self.gateway, signal.SIGINT)):
                    if proc is None:
                        continue
                    try:
                        codes[name] = proc.stop(sig, self.stop_timeout_s)
                    finally:
                        proc.close()
                if self._namespace is not None:
                    self._namespace.delete()
                    self._namespace = None
            finally:
                with _registry_lock:
                    _live_stacks.discard(self)
        return codes

    def __enter__(self) -> Stack:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()


FIRST_POLL_S = 0.002
"""`wait_for`'s first pause (s), doubled at each poll up to its interval: what a stack's caller waits for
(a held tick, a reset's step) is mostly a tick or two away, a few ms at the speed of the physics."""


def wait_for(predicate, timeout_s: float, interval_s: float = 0.02) -> bool:
    """Poll `predicate()` until it is true or `timeout_s` of wall time passed; its last value. The pauses
    grow from FIRST_POLL_S to `interval_s`."""
    deadline = time.monotonic() + timeout_s
    pause_s = min(FIRST_POLL_S, interval_s)
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return bool(predicate())
        time.sleep(pause_s)
        pause_s = min(2.0 * pause_s, interval_s)
