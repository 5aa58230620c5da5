"""The console headless against a live gateway and emulator (kinematic plant, lockstep) from `Stack`.

Everything is read off the screen the operator would see. Waits are bounded only so a broken run
fails instead of hanging (`LIVE_STEPS` UI pauses); nothing asserts a speed.
"""

from __future__ import annotations

import asyncio
import re
from collections.abc import AsyncIterator, Iterator, Sequence
from contextlib import asynccontextmanager, contextmanager
from pathlib import Path
from typing import Any

import pytest
from textual.pilot import Pilot
from textual.widgets import Input

from console import panels
from console.app import ConsoleApp
from console.commands import load_command_specs
from gateway.stack import Stack
from procedures.api import Conductor
from procedures.campaign import run_campaign
from procedures.client import GroundClient
from wire.netns import namespaces_supported

pytestmark = [
    pytest.mark.netns,
    pytest.mark.skipif(not namespaces_supported()[0], reason=namespaces_supported()[1]),
]

SIZE = (140, 44)
LIVE_STEPS = 1200
"""UI pauses of 0.05 s a live wait may take before it fails (a safety net, not a speed requirement)."""
LIVE_WALL_S = 90.0
"""Wall seconds a live wait may take before it fails, so a broken run fails before pytest's timeout."""
GATEWAY_ARGS = ("--silence", "5", "--authority-timeout", "20")
"""As the campaign runs it: on a loaded machine a 1 s stall of the emulator would latch the gateway's
silence stop and refuse every command, and a starved keepalive would lose the console's authority
(seen at load 30: the procedure's NAV_GOAL refused, "no command authority"); these tests are about
neither."""

PANIC_DRIVE_M = 20.0
"""The drive the panic test stops (m, two thirds of the 30 m cable): long enough that the panic lands
mid-drive however fast the stack runs (a lockstep stack runs as fast as the machine: 5 m, two minutes of
sim, took ~3 s of wall here, less than the headless console's reaction under load)."""
PANIC_STOP_BOUND_S = 1.0
"""Sim seconds from the panic to every wheel stopped: the bound of the matrix's panic scenario."""

PANIC_RE = re.compile(r"PANIC latched\s+at t (\d+\.\d+) s")
WHEEL_RATE_RE = re.compile(r"\b[LR][FMR]\s+([+-]\d+\.\d{4})\b")
POSE_RE = re.compile(r"x (-?\d+\.\d+) m  y (-?\d+\.\d+) m")
TICK_RE = re.compile(r"tick (\d+)")


@asynccontextmanager
async def live_console(
    tmp_path: Path, sim_args: Sequence[str] = ()
) -> AsyncIterator[tuple[ConsoleApp, Pilot, Stack]]:
    """A Stack (gateway + kinematic emulator), a GroundClient on it, and the console running headless."""
    with Stack(plant="kinematic", run_dir=tmp_path, sim_args=sim_args, gateway_args=GATEWAY_ARGS) as stack:
        link = GroundClient(stack.zenoh_port, "console-live")
        try:
            app = ConsoleApp(link, load_command_specs(), endpoint=f"tcp/127.0.0.1:{stack.zenoh_port}")
            async with app.run_test(size=SIZE) as pilot:
                yield app, pilot, stack
        finally:
            link.close()


def shown_pose(text: str) -> tuple[float, float]:
    """The onboard (x, y) in metres as the pose panel shows it."""
    match = POSE_RE.search(text)
    assert match is not None, f"no pose on the screen:\n{text}"
    return float(match.group(1)), float(match.group(2))


def accepted_id(text: str, line: str) -> int | None:
    """The command id the answer line gave `line`, if it was accepted."""
    match = re.search(r"accepted #(\d+) " + re.escape(line), text)
    return int(match.group(1)) if match else None


def shown_tick(text: str) -> int:
    match = TICK_RE.search(text)
    assert match is not None, f"no tick on the screen:\n{text}"
    return int(match.group(1))


async def submit(pilot: Pilot, line: str) -> None:
    """Put a whole line in the command line and press Enter."""
    pilot.app.query_one("#cmdline", Input).value = line
    await pilot.press("enter")


async def take_authority(pilot: Pilot, screen: Any) -> None:
    await screen.until(
        pilot, lambda: "tick " in screen.text(pilot.app), "telemetry", steps=LIVE_STEPS, wall_s=LIVE_WALL_S
    )
    await pilot.press("f2")
    await screen.until(
        pilot,
        lambda: "authority HELD" in screen.text(pilot.app),
        "authority",
        steps=LIVE_STEPS,
        wall_s=LIVE_WALL_S,
    )


async def test_a_typed_command_moves_the_rover(tmp_path: Path, screen: Any) -> None:
    async with live_console(tmp_path) as (app, pilot, _stack):
        await take_authority(pilot, screen)
        assert shown_pose(screen.text(app)) == (0.0, 0.0)
        await submit(pilot, "NAV_GOAL x_m=1.0 y_m=0.3")
        await screen.until(
            pilot,
            lambda: "accepted #" in screen.text(app),
            "NAV_GOAL accepted",
            steps=LIVE_STEPS,
            wall_s=LIVE_WALL_S,
        )
        # Typed key by key with the completion: "ARC_T" + Tab -> "ARC_TO ", Tab -> "ARC_TO arc_length_m=".
        await pilot.press(*"ARC_T", "tab", "tab", *"1.5")
        assert app.query_one("#cmdline", Input).value == "ARC_TO arc_length_m=1.5"
        await pilot.press("enter")
        await screen.until(
            pilot,
            lambda: accepted_id(screen.text(app), "ARC_TO arc_length_m=1.5") is not None,
            "ARC_TO accepted",
            steps=LIVE_STEPS,
            wall_s=LIVE_WALL_S,
        )
        command_id = accepted_id(screen.text(app), "ARC_TO arc_length_m=1.5")
        await screen.until(
            pilot,
            lambda: re.search(rf"completed\s+#{command_id} ARC_TO", screen.text(app)) is not None,
            "ARC_TO completed in the event log",
            steps=LIVE_STEPS,
            wall_s=LIVE_WALL_S,
        )
        await screen.until(
            pilot, lambda: "active  idle" in screen.text(app), "idle", steps=LIVE_STEPS, wall_s=LIVE_WALL_S
        )
        text = screen.text(app)
        x, y = shown_pose(text)
        assert abs(x - 1.0) < 0.1 and abs(y - 0.3) < 0.1, f"rover at ({x}, {y}), goal (1.0, 0.3)"
        range_m = re.search(r"range (\d+\.\d+) m", text)
        assert range_m is not None and float(range_m.group(1)) < 0.1


async def test_an_invalid_command_shows_the_gateway_reason_and_nothing_moves(
    tmp_path: Path, screen: Any
) -> None:
    async with live_console(tmp_path) as (app, pilot, _stack):
        await take_authority(pilot, screen)
        await submit(pilot, "ARC_TO arc_length_m=1")
        await screen.until(
            pilot,
            lambda: "no navigation goal (send NAV_GOAL first)" in screen.text(app),
            "the no-goal rejection",
            steps=LIVE_STEPS,
            wall_s=LIVE_WALL_S,
        )
        assert "rejected ARC_TO arc_length_m=1: " in screen.text(app)
        await submit(pilot, "ARC arc_length_m=900 delta_heading_rad=0")
        await screen.until(
            pilot,
            lambda: "beyond the limit" in screen.text(app),
            "the limit rejection",
            steps=LIVE_STEPS,
            wall_s=LIVE_WALL_S,
        )
        start_tick = shown_tick(screen.text(app))
        await screen.until(
            pilot,
            lambda: shown_tick(screen.text(app)) > start_tick + 40,
            "40 more ticks",
            steps=LIVE_STEPS,
            wall_s=LIVE_WALL_S,
        )
        assert shown_pose(screen.text(app)) == (0.0, 0.0)
        assert "active  idle" in screen.text(app)


def first_stop_after(wheel_trace: Sequence[tuple[float, float]], after_s: float) -> float | None:
    """Sim time of the first telemetry sample at or after `after_s` from which the six-wheel
    rotation counter (deg) no longer advances (< 0.1 deg to the next sample)."""
    samples = [(t, deg) for t, deg in wheel_trace if t >= after_s]
    for (time_s, before), (_next_s, after) in zip(samples, samples[1:], strict=False):
        if abs(after - before) < 0.1:
            return time_s
    return None


async def test_the_panic_key_stops_a_drive_and_the_display_shows_the_latch(
    tmp_path: Path, screen: Any
) -> None:
    async with live_console(tmp_path) as (app, pilot, stack):
        observer = await asyncio.to_thread(
            Conductor.connect, stack.zenoh_port, client_id="observer", take_authority=False
        )
        try:
            await take_authority(pilot, screen)
            await submit(pilot, f"ARC arc_length_m={PANIC_DRIVE_M:g} delta_heading_rad=0")
            await screen.until(
                pilot,
                lambda: accepted_id(screen.text(app), f"ARC arc_length_m={PANIC_DRIVE_M:g}") is not None,
                "the drive accepted",
                steps=LIVE_STEPS,
                wall_s=LIVE_WALL_S,
            )
            command_id = accepted_id(screen.text(app), f"ARC arc_length_m={PANIC_DRIVE_M:g}")
            await screen.until(
                pilot,
                lambda: shown_pose(screen.text(app))[0] > 0.1,
                "the rover moving",
                steps=LIVE_STEPS,
                wall_s=LIVE_WALL_S,
            )
            await pilot.press("f1")
            await screen.until(
                pilot,
                lambda: PANIC_RE.search(screen.text(app)) is not None,
                "the panic answer",
                steps=LIVE_STEPS,
                wall_s=LIVE_WALL_S,
            )
            panic_s = float(PANIC_RE.search(screen.text(app)).group(1))
            await screen.until(
                pilot,
                lambda: "PANIC STOP LATCHED" in screen.text(app),
                "the latch in the mode panel",
                steps=LIVE_STEPS,
                wall_s=LIVE_WALL_S,
            )
            assert "PANIC LATCHED" in screen.text(app).splitlines()[0]
            await screen.until(
                pilot,
                lambda: re.search(rf"faulted\s+#{command_id} ARC.*panic", screen.text(app)) is not None,
                "the drive faulted by the panic stop",
                steps=LIVE_STEPS,
                wall_s=LIVE_WALL_S,
            )
            text = screen.text(app)
            x_latched, tick_latched = shown_pose(text)[0], shown_tick(text)
            assert x_latched < PANIC_DRIVE_M - 0.1
            await screen.until(
                pilot,
                lambda: shown_tick(screen.text(app)) > tick_latched + 40,
                "40 more ticks",
                steps=LIVE_STEPS,
                wall_s=LIVE_WALL_S,
            )
            text = screen.text(app)
            assert abs(shown_pose(text)[0] - x_latched) < 0.01, "the rover kept moving after the latch"
            rates = [float(r) for r in WHEEL_RATE_RE.findall(text)]
            assert len(rates) == 6 and all(abs(r) < 1e-3 for r in rates), f"wheel rates on screen {rates}"
            stopped_s = first_stop_after(observer.wheel_trace, panic_s)
            print(f"console panic: latched at {panic_s} s, wheels stopped at {stopped_s} s (sim)")
            assert stopped_s is not None and stopped_s - panic_s <= PANIC_STOP_BOUND_S, (
                f"panic at {panic_s} s, wheels stopped at {stopped_s} s (sim)"
            )
            await submit(pilot, "ARC arc_length_m=1 delta_heading_rad=0")
            await screen.until(
                pilot,
                lambda: "panic stop latched: reset first" in screen.text(app),
                "the refusal while latched",
                steps=LIVE_STEPS,
                wall_s=LIVE_WALL_S,
            )
            await pilot.press("f5")
            await screen.until(
                pilot,
                lambda: "Reset the gateway?" in screen.text(app),
                "the dialog",
                steps=LIVE_STEPS,
                wall_s=LIVE_WALL_S,
            )
            await pilot.click("#confirm-yes")
            await screen.until(
                pilot,
                lambda: "estop   clear" in screen.text(app),
                "the latch cleared",
                steps=LIVE_STEPS,
                wall_s=LIVE_WALL_S,
            )
            assert "reset: reset" in screen.text(app)
            assert "PANIC LATCHED" not in screen.text(app).splitlines()[0]
        finally:
            observer.close()


async def test_the_umbilical_warning_appears_as_the_rover_nears_the_limit(
    tmp_path: Path, screen: Any
) -> None:
    async with live_console(tmp_path, sim_args=["--cable-length", "2.0"]) as (app, pilot, _stack):
        await take_authority(pilot, screen)
        assert "umbilical" in app.telemetry, "vstb/telemetry has no umbilical (DESIGN.md lists it)"
        await screen.until(
            pilot,
            lambda: "cable ok" in screen.text(app),
            "the cable ok",
            steps=LIVE_STEPS,
            wall_s=LIVE_WALL_S,
        )
        await submit(pilot, "ARC arc_length_m=1.9 delta_heading_rad=0")
        await screen.until(
            pilot,
            lambda: re.search(r"(accepted #\d+|rejected) ARC arc_length_m=1.9", screen.text(app)) is not None,
            "the answer to the drive",
            steps=LIVE_STEPS,
            wall_s=LIVE_WALL_S,
        )
        assert accepted_id(screen.text(app), "ARC arc_length_m=1.9") is not None, screen.text(app)
        await screen.until(
            pilot,
            lambda: "UMBILICAL NEAR LIMIT" in screen.text(app),
            "the umbilical warning",
            steps=LIVE_STEPS,
            wall_s=LIVE_WALL_S,
        )
        assert app.query_one("#umbilical").has_class("warn") or app.query_one("#umbilical").has_class(
            "critical"
        )
        assert shown_pose(screen.text(app))[0] >= 0.85 * 2.0 - 0.05


async def test_one_campaign_test_runs_from_the_console_with_its_report(
    tmp_path: Path, screen: Any, link: Any
) -> None:
    out = tmp_path / "campaign"
    app = ConsoleApp(link, load_command_specs(), campaign_runner=run_campaign, campaign_out=out)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("f7")
        app.query_one("#campaign-only", Input).value = "T3.2/negative waydisc"
        await pilot.click("#campaign-run")
        await screen.until(
            pilot,
            lambda: "campaign passed" in screen.text(app),
            "the campaign passing",
            steps=LIVE_STEPS,
            wall_s=LIVE_WALL_S,
        )
        text = screen.text(app)
        assert "started T3.2/negative waydisc" in text and "PASS T3.2/negative waydisc" in text
        assert "1 of 1 passed, 0 failed" in text
    assert (out / "report.json").is_file()


PROCEDURE = """
from procedures.api import Conductor
from procedures.frames import SitePoint


def procedure(tc: Conductor, report) -> None:
    report("goal 1.2 m ahead, 0.4 m right", 0.2)
    tc.send_and_assert("NAV_GOAL", {"x_m": 1.2, "y_m": 0.4})
    report("ARC_TO with a 0.3 m waydisc", 0.5)
    reply = tc.send_and_assert("ARC_TO", {"arc_length_m": 2.0, "waydisc_m": 0.3})
    tc.await_completion(reply.command_id, timeout_sim_s=200.0)
    report("pointing at the goal", 0.9)
    tc.assert_pointing(SitePoint(1.2, 0.4), end="front", tol_rad=0.1)
"""


@contextmanager
def _console_on_a_live_stack(tmp_path: Path) -> Iterator[tuple[ConsoleApp, GroundClient]]:
    """A console (app, link) on a kinematic stack of its own, whose procedures connect as it does."""
    with Stack(plant="kinematic", run_dir=tmp_path / "stack", gateway_args=GATEWAY_ARGS) as stack:
        link = GroundClient(stack.zenoh_port, "console-live")
        try:
            yield ConsoleApp(
                link,
                load_command_specs(),
                conductor_factory=lambda: Conductor.connect(
                    stack.zenoh_port, client_id="console-live", take_authority=False
                ),
            ), link
        finally:
            link.close()


async def _start_procedure(pilot: Any, app: ConsoleApp, screen: Any, path: Path) -> None:
    """Take authority, open the Procedures tab, and run the procedure file at `path`."""
    await take_authority(pilot, screen)
    await pilot.press("f7")
    app.query_one("#procedure-file", Input).value = str(path)
    await pilot.click("#procedure-run")


async def test_a_procedure_runs_from_the_console_with_its_authority(tmp_path: Path, screen: Any) -> None:
    path = tmp_path / "approach.py"
    path.write_text(PROCEDURE)
    with _console_on_a_live_stack(tmp_path) as (app, link):
        async with app.run_test(size=SIZE) as pilot:
            await _start_procedure(pilot, app, screen, path)
            await screen.until(
                pilot,
                lambda: re.search(r"procedure (passed|failed)", screen.text(app)) is not None,
                "the procedure ending",
                steps=LIVE_STEPS,
                wall_s=LIVE_WALL_S,
            )
            assert "procedure passed" in screen.text(app), screen.text(app)
            text = screen.text(app)
            assert "ARC_TO with a 0.3 m waydisc" in text and "pointing at the goal" in text
            await pilot.press("f6")
            await screen.until(
                pilot,
                lambda: "waydisc 0.30 m" in screen.text(app),
                "the waydisc on the live tab",
                steps=LIVE_STEPS,
                wall_s=LIVE_WALL_S,
            )
            assert "authority HELD" in screen.text(app)


QUIT_PROCEDURE = """
from pathlib import Path


def procedure(tc, report) -> None:
    reply = tc.send_and_assert("ARC", {{"arc_length_m": {drive}, "delta_heading_rad": 0.0}})
    report("driving", 0.1)
    try:
        tc.await_completion(reply.command_id, timeout_sim_s=1000.0)
    except BaseException as exc:
        Path({out!r}).write_text(type(exc).__name__)
        raise
    Path({out!r}).write_text("completed")
"""


async def test_quit_mid_procedure_latches_the_panic_and_ends_the_procedure(
    tmp_path: Path, screen: Any
) -> None:
    out = tmp_path / "seen.txt"
    path = tmp_path / "drive.py"
    path.write_text(QUIT_PROCEDURE.format(drive=PANIC_DRIVE_M, out=str(out)))
    with _console_on_a_live_stack(tmp_path) as (app, link):
        async with app.run_test(size=SIZE) as pilot:
            await _start_procedure(pilot, app, screen, path)
            await screen.until(pilot, lambda: "driving" in screen.text(app), "the drive",
                               steps=LIVE_STEPS, wall_s=LIVE_WALL_S)
            job = app.jobs.job
            await pilot.press("ctrl+q")
            await screen.until(pilot, lambda: "A procedure is running" in screen.text(app),
                               "the quit dialog", steps=LIVE_STEPS, wall_s=LIVE_WALL_S)
            await pilot.press("y")
            await screen.until(pilot, lambda: not app.is_running, "the app exiting",
                               steps=LIVE_STEPS, wall_s=LIVE_WALL_S)
        assert job is not None
        job.thread.join(LIVE_WALL_S)
        assert not job.alive()
        assert out.read_text() != "completed"  # the drive did not run to its end
        assert app.quit_notes[0].startswith("panic latched"), app.quit_notes
        assert panels.estop_latched(link.status())
