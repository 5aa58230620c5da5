"""The real `vstb gateway` process under Stack, over udp_multicast in a private namespace.

A scripted testbed in this process plays the emulator, so these run before (and without) vstb_sim.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import threading
from collections import Counter

import pytest

from gateway.stack import Stack, StackError, live_stacks, wait_for
from logs.review import review
from vstb_sim.standin.testbed import ScriptedTestbed
from wire.codec import frame_id
from wire.netns import PrivateNamespace, namespaces_supported
from wire.transport import open_bus

SYNC_KEY, HEARTBEAT_KEY = (f"0x{frame_id(name):03X}" for name in ("SYNC", "GATEWAY_HEARTBEAT"))
pytestmark = [pytest.mark.netns,
              pytest.mark.skipif(not namespaces_supported()[0], reason=namespaces_supported()[1])]


class Listener:
    """Counts every frame on the bus per ID, from before the gateway starts until after it ends."""

    def __init__(self, spec: str) -> None:
        self.bus = open_bus(spec)
        self.counts: Counter = Counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is not None:
                self.counts[msg.arbitration_id] += 1

    def close(self) -> Counter:
        self._stop.set()
        self._thread.join()
        while (msg := self.bus.recv(timeout=0.3)) is not None:
            self.counts[msg.arbitration_id] += 1
        self.bus.shutdown()
        return self.counts


def test_the_mcap_holds_every_frame_the_bus_carried_and_sigint_closes_it(tmp_path):
    with PrivateNamespace() as ns:
        spec = f"udp_multicast:239.74.163.2@{ns.name}"
        listener = Listener(spec)
        try:
            # a 10 s silence bound: a loaded machine that stalls the scripted testbed past the 1 s default
            # makes the gateway stop everything with one more heartbeat, which is not what this counts
            with Stack(netns=ns.name, start_sim=False, run_dir=tmp_path,
                       gateway_args=["--silence", "10"]) as stack:
                assert stack.can_spec == spec
                bus = open_bus(spec)
                testbed = ScriptedTestbed(bus, stack.imu_port)
                try:
                    for _ in range(25):
                        testbed.step()
                finally:
                    testbed.close()
                    bus.shutdown()
                assert testbed.missed_heartbeats == 0
                codes = stack.stop()
                assert codes["gateway"] == 0
                log_path = stack.log_path
        finally:
            counts = listener.close()
    report = review(log_path)
    assert report["truncated"] is False
    on_bus = {f"0x{i:03X}": n for i, n in sorted(counts.items())}
    assert report["frames_by_id"] == on_bus
    assert on_bus[SYNC_KEY] == 25 and on_bus[HEARTBEAT_KEY] == 26  # 25 ticks + the stop on the way out
    stderr = (tmp_path / "gateway.stderr.log").read_text()
    assert "0 dropped" in stderr


def _syncs_on_disk(log_path) -> int:
    """SYNC frames review can read from the MCAP the gateway is still writing (0 while it cannot)."""
    try:
        return int(review(log_path)["frames_by_id"].get(SYNC_KEY, 0))
    except Exception:  # a chunk half-written at this instant: ask again  # noqa: BLE001
        return 0


def test_a_gateway_killed_with_sigkill_leaves_a_log_review_can_read(tmp_path):
    with Stack(start_sim=False, run_dir=tmp_path) as stack:
        bus = open_bus(stack.can_spec)
        testbed = ScriptedTestbed(bus, stack.imu_port)
        try:
            for _ in range(40):
                testbed.step()
            # until these ticks are on disk (a poll, not a 0.6 s sleep a loaded machine may outlast)
            assert wait_for(lambda: _syncs_on_disk(stack.log_path) >= 40, 60.0), "40 SYNCs never flushed"
            assert stack.kill_gateway(signal.SIGKILL) == -signal.SIGKILL
            testbed.heartbeat_timeout_s = 0.2
            for _ in range(3):  # the testbed goes on: no answer now
                testbed.step()
        finally:
            testbed.close()
            bus.shutdown()
        assert testbed.missed_heartbeats == 3
        log_path = stack.log_path
    report = review(log_path)
    assert report["truncated"] is True
    assert report["frames_by_id"][SYNC_KEY] == 40  # every SYNC before the kill was recovered
    assert report["recovered_messages"] > 40 * 12


def test_sigterm_stops_the_gateway_cleanly_with_a_complete_log(tmp_path):
    with Stack(start_sim=False, run_dir=tmp_path) as stack:
        bus = open_bus(stack.can_spec)
        testbed = ScriptedTestbed(bus, stack.imu_port)
        try:
            for _ in range(5):
                testbed.step()
        finally:
            testbed.close()
            bus.shutdown()
        assert stack.kill_gateway(signal.SIGTERM) == 0
        log_path = stack.log_path
    report = review(log_path)
    assert report["truncated"] is False and report["summary_message_count"] == report["recovered_messages"]
    assert report["frames_by_id"][SYNC_KEY] == 5


def test_a_process_that_fails_to_start_is_named_with_its_stderr_and_cleaned_up(tmp_path):
    with pytest.raises(StackError) as err:
        Stack(start_sim=False, run_dir=tmp_path, gateway_args=["--authority-timeout", "-1"]).start()
    text = str(err.value)
    assert "vstb gateway" in text and "exited with status 2" in text and "--authority-timeout" in text
    namespaces = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert f"vstb-{os.getpid()}-" not in namespaces



class _Signalled(BaseException):  # noqa: N818 - stands for procedures.interrupt.Interrupted
    """What a signal handler raises in the main thread (as procedures.interrupt does for SIGINT)."""


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except FileNotFoundError:
        return False


def test_a_signal_during_stop_is_raised_only_once_the_stack_is_stopped(tmp_path):
    """An interrupt that lands while stop() waits for a slow emulator used to abandon the stop half
    done: the gateway left running, the namespace kept, the stack no longer listed as live."""
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers run in the main thread only")
    stack = Stack(run_dir=tmp_path).start()
    pids, namespace = stack.pids, stack.netns

    def raise_signalled(_signum, _frame):
        raise _Signalled

    previous = signal.signal(signal.SIGUSR1, raise_signalled)
    os.kill(pids["sim"], signal.SIGSTOP)  # a starved emulator: the stop waits for it
    timers = [threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGUSR1)),
              threading.Timer(1.5, os.kill, (pids["sim"], signal.SIGCONT))]
    try:
        for timer in timers:
            timer.start()
        with pytest.raises(_Signalled):
            stack.stop()
        assert not _running(pids["sim"]) and not _running(pids["gateway"])
        assert not os.path.exists(f"/run/netns/{namespace}")
        assert stack not in live_stacks()
    finally:
        for timer in timers:
            timer.cancel()
        signal.signal(signal.SIGUSR1, previous)
        for pid in pids.values():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        stack.stop()
        subprocess.run(["ip", "netns", "del", namespace], capture_output=True, check=False)
