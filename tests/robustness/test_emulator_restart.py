"""Issue 16, defect 1 end to end: the emulator process killed and started again under a live gateway.

No wheel turns on the restarted testbed until someone commands after the reset: every DRIVE_CMD the
gateway sends from the silence latch on has RATE_CMD 0 — through the silence, the restart, the reset, and
sim time after it — while a command sent after the reset does turn the wheels (so the tap sees
commanded motion when there is some). Waits are bounded polls on what the stack reports.
"""

from __future__ import annotations

import signal

from wire.codec import DRIVE_CMD, Codec, frame_id

CODEC = Codec()
DRIVE_CMD_IDS = {frame_id(name) for name in DRIVE_CMD.values()}
GATEWAY_ARGS = ["--silence", "3"]
"""The silence bound (wall s): long enough that a loaded machine does not latch one mid-drive, short
enough for the test to reach it soon after the kill."""


def _drive_rates(live, since_frame: int) -> list[float]:
    frames = [f for _, f in live.tap.snapshot()[since_frame:] if f.arbitration_id in DRIVE_CMD_IDS]
    return [float(CODEC.decode(f).signals["RATE_CMD"]) for f in frames]


def test_a_restarted_emulator_turns_no_wheel_until_commanded_after_the_reset(fresh_live) -> None:
    live = fresh_live(seed=2, gateway_args=GATEWAY_ARGS)
    since, command_id = live.drive(arc_length_m=6.0)
    live.stack.kill_sim(signal.SIGKILL)
    faulted = live.wait_event(since, ("faulted",), command_id=command_id)
    assert faulted["reason"] == "testbed silent", faulted
    # From the latch on. Before it, the tick the gateway answered as the kill landed still carries the
    # drive's rate (seen: 6 frames 4 ms after the kill, to an emulator that was already gone).
    latched_at_frame = len(live.tap.snapshot())

    refused = live.client.reset()
    assert refused["status"] == "rejected" and "testbed silent" in refused["reason"], refused
    queued = live.client.command("ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0})  # issue's case
    old_sim_s = live.sim_time_s()

    live.stack.restart_sim()
    assert live.wait(lambda: live.sim_time_s() < old_sim_s), "no truth from the restarted emulator"
    live.wait_sim(2.0)  # the restarted testbed runs; the gateway must keep every wheel still
    rates = _drive_rates(live, latched_at_frame)
    assert rates and all(rate == 0.0 for rate in rates), f"wheels commanded before any reset: {set(rates)}"

    def reset_ok() -> bool:  # refused until every drive and steer node reported after the restart
        return live.client.reset().get("status") == "reset"

    assert live.wait(reset_ok), "the gateway never accepted a reset on the restarted testbed"
    live.wait_sim(2.0)  # what was queued before the silence (the ARC above) must not run now
    rates = _drive_rates(live, latched_at_frame)
    assert all(rate == 0.0 for rate in rates), (
        f"a wheel turned after the reset with no new command (queued reply {queued}): {set(rates)}")

    commanded_at_frame = len(live.tap.snapshot())
    reply = live.client.command("ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0})
    assert reply.accepted, reply
    assert live.wait(lambda: any(rate != 0.0 for rate in _drive_rates(live, commanded_at_frame))), \
        "a command after the reset did not turn the wheels"
