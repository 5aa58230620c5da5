"""The console app headless against a fake feed: layout, threads, command line, panic, reset, campaign."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

from textual.widgets import Input, ProgressBar

from console.app import ConsoleApp
from console.commands import load_command_specs
from procedures.api import Conductor
from procedures.results import ProgressUpdate

SIZE = (140, 44)


async def submit(pilot: Any, line: str) -> None:
    """Put a whole line in the command line and press Enter (typing it key by key is slow)."""
    pilot.app.query_one("#cmdline", Input).value = line
    await pilot.press("enter")



def _unwrapped(text: str) -> str:
    """Screen text without row breaks, panel borders and spaces, so a message wrapped across rows reads
    whole."""
    return "".join(ch for ch in text if not ch.isspace() and ch not in "│▊▎")


def make_app(link: Any, **kwargs: Any) -> ConsoleApp:
    return ConsoleApp(link, load_command_specs(), endpoint="tcp/127.0.0.1:1", **kwargs)


async def test_panels_show_one_tick_delivered_on_another_thread(link: Any, tick: Any, screen: Any) -> None:
    app = make_app(link)
    async with app.run_test(size=SIZE) as pilot:
        link.feed_from_thread(
            [tick()],
            [
                {
                    "kind": "started",
                    "time_s": 9.5,
                    "command_id": 3,
                    "command": "ARC_TO",
                    "reason": "",
                    "detail": {},
                }
            ],
        )
        expected = [
            "x 1.000 m  y 0.500 m",
            "heading 17.2 deg",
            "goal x 4.000 m  y 2.000 m",
            "range 3.354 m  bearing +9.4 deg",
            "waydisc 0.50 m",
            "LF  +0.1000   RF  +0.1300",
            "LF    +11.5   RF     +5.7",
            "active  #3 ARC_TO arc_length_m=3",
            "waydisc_m=0.5",
            "40 %",
            "queue   1 waiting",
            "#4 ARC_UNTIL_TO",
            "GUARDED ON   VO off",
            "out 5.00 m of 20.00 m (25 %)",
            "slack 15.00 m   tension 3.0 N",
            "wheel 720.0 deg  (2.00 rev)",
            "started",
            "#3 ARC_TO",
        ]
        # One redraw updates every panel; the panels whose height changes show after the next layout.
        await screen.until(pilot, lambda: all(e in screen.text(app) for e in expected), "every panel")
        text = screen.text(app)
        assert "X" in text  # the goal on the plot
        assert "waiting for telemetry" not in text


async def test_a_flood_of_ticks_is_drawn_at_the_redraw_rate_showing_the_latest(
    link: Any, tick: Any, screen: Any
) -> None:
    app = make_app(link)
    # 1/128 m a tick (exact in binary): a track point every second tick, as TRACK_STEP_M is 1 cm.
    ticks = [
        tick(tick=k, time_s=k * 0.125, pose={"x": k / 128.0, "y": 0.0, "heading": 0.0}) for k in range(3000)
    ]
    async with app.run_test(size=SIZE) as pilot:
        link.feed_from_thread(ticks)
        await screen.until(pilot, lambda: "tick 2999" in screen.text(app), "the last tick")
        assert app.feed.received == 3000
        assert app.redraws < 100
        assert len(app.feed.snapshot().track) == 1500


async def test_typed_command_is_sent_and_the_answer_shown(link: Any, tick: Any, screen: Any) -> None:
    app = make_app(link)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("f2")
        await screen.until(pilot, lambda: "authority HELD" in screen.text(app), "authority held")
        await pilot.press(*"ARC_TO arc_length_m=3 waydisc_m=0.5", "enter")
        await screen.until(pilot, lambda: "accepted #1" in screen.text(app), "the acceptance")
        assert link.commands == [("ARC_TO", {"arc_length_m": 3.0, "waydisc_m": 0.5})]
        assert app.query_one("#cmdline", Input).value == ""


async def test_rejections_show_the_gateway_reason_and_malformed_lines_are_not_sent(
    link: Any, tick: Any, screen: Any
) -> None:
    app = make_app(link)
    async with app.run_test(size=SIZE) as pilot:
        await submit(pilot, "ARC_TO arc_length_m=1")
        await screen.until(pilot, lambda: "no command authority" in screen.text(app), "the authority refusal")
        await pilot.press("f2")
        await screen.until(pilot, lambda: "authority HELD" in screen.text(app), "authority held")
        await submit(pilot, "ARC_TO arc_length_m=900")
        await screen.until(pilot, lambda: "beyond the limit 50" in screen.text(app), "the limit rejection")
        assert (
            "rejected ARC_TO arc_length_m=900: ARC_TO arc_length_m=900 m: beyond the limit 50"
            in screen.text(app)
        )
        sent = len(link.commands)
        await submit(pilot, "ARC_TO speed=3")
        await screen.until(pilot, lambda: "not sent (console)" in screen.text(app), "the local syntax error")
        assert "ARC_TO has no argument 'speed'" in screen.text(app)
        assert len(link.commands) == sent


async def test_tab_completes_and_the_help_line_follows_the_typing(link: Any, tick: Any, screen: Any) -> None:
    app = make_app(link)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press(*"ARC_UNTIL_")
        await screen.until(
            pilot, lambda: "ARC_UNTIL_TO" in app.query_one("#cmdline", Input)._suggestion, "a suggestion"
        )
        await pilot.press("tab")
        assert app.query_one("#cmdline", Input).value == "ARC_UNTIL_TO "
        await pilot.press("tab")
        assert app.query_one("#cmdline", Input).value == "ARC_UNTIL_TO arc_length_m="
        await pilot.press(*"2 del", "tab")
        assert app.query_one("#cmdline", Input).value == "ARC_UNTIL_TO arc_length_m=2 delta_heading_rad="
        await screen.until(
            pilot, lambda: "heading change over the arc" in screen.text(app), "the argument help"
        )
        assert "delta_heading_rad (rad, -12.57..12.57, -720..720 deg)" in screen.text(app)


async def test_panic_key_works_while_typing_in_a_dialog_and_on_the_other_tab(
    link: Any, tick: Any, screen: Any
) -> None:
    app = make_app(link)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press(*"ARC_TO arc")  # focus is in the command line, mid-word
        await pilot.press("f1")
        await screen.until(pilot, lambda: len(link.panics) == 1, "the first panic")
        await pilot.press("f5")
        await screen.until(pilot, lambda: "Reset the gateway?" in screen.text(app), "the reset dialog")
        await pilot.press("f1")
        await screen.until(pilot, lambda: len(link.panics) == 2, "the panic from the dialog")
        await pilot.press("n")
        await pilot.press("f7")
        app.query_one("#campaign-matrix", Input).focus()
        await pilot.press("f1")
        await screen.until(pilot, lambda: len(link.panics) == 3, "the panic from the procedures tab")
        assert link.panics == ["console:console-test"] * 3
        assert link.resets == 0
        link.feed_from_thread([tick(estop=True, faults=["panic stop"])])
        await pilot.press("f6")
        await screen.until(
            pilot, lambda: "PANIC STOP LATCHED" in screen.text(app), "the latch in the mode panel"
        )
        assert "PANIC LATCHED" in screen.text(app).splitlines()[0]
        assert "faults  panic stop" in screen.text(app)


async def test_reset_asks_first_and_only_resets_on_yes(link: Any, tick: Any, screen: Any) -> None:
    app = make_app(link)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("f5")
        await screen.until(pilot, lambda: "Reset the gateway?" in screen.text(app), "the reset dialog")
        await pilot.click("#confirm-no")
        await screen.until(pilot, lambda: "reset cancelled" in screen.text(app), "the cancellation")
        assert link.resets == 0
        await pilot.pause(0.3)  # a Button ignores a click during its press animation
        await pilot.press("f5")
        await screen.until(pilot, lambda: "Reset the gateway?" in screen.text(app), "the reset dialog again")
        await pilot.click("#confirm-yes")
        await screen.until(pilot, lambda: "reset: reset" in screen.text(app), "the reset answer")
        assert link.resets == 1


async def test_umbilical_warning_as_the_cable_runs_out(link: Any, tick: Any, screen: Any) -> None:
    app = make_app(link)
    async with app.run_test(size=SIZE) as pilot:
        link.feed_from_thread([tick(umbilical={"paid_out_m": 10.0, "length_m": 20.0, "tension_n": 1.0})])
        await screen.until(pilot, lambda: "cable ok" in screen.text(app), "the cable ok")
        link.feed_from_thread([tick(umbilical={"paid_out_m": 17.6, "length_m": 20.0, "tension_n": 8.0})])
        await screen.until(pilot, lambda: "UMBILICAL NEAR LIMIT" in screen.text(app), "the warning")
        assert app.query_one("#umbilical").has_class("warn")
        link.feed_from_thread(
            [tick(umbilical={"paid_out_m": 19.9, "length_m": 20.0, "tension_n": 80.0, "taut": True})]
        )
        await screen.until(pilot, lambda: "UMBILICAL AT LIMIT" in screen.text(app), "the alarm")
        assert app.query_one("#umbilical").has_class("critical")


async def test_campaign_runs_in_the_background_with_its_progress(link: Any, screen: Any) -> None:
    calls: list[dict[str, Any]] = []

    def runner(**kwargs: Any) -> SimpleNamespace:
        calls.append(kwargs)
        progress = kwargs["progress"]
        progress(ProgressUpdate(0, 3, "T3-1-front"))
        progress(ProgressUpdate(1, 3, "T3-1-front", SimpleNamespace(passed=True, reason="")))
        progress(ProgressUpdate(2, 3, "T3-2-left", SimpleNamespace(passed=False, reason="moved 0.3 m")))
        progress(ProgressUpdate(3, 3, "T4-3-back", SimpleNamespace(passed=True, reason="")))
        return SimpleNamespace(summary={"total": 3, "passed": 2, "failed": 1})

    app = make_app(link, campaign_runner=runner)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("f7")
        app.query_one("#campaign-only", Input).value = "T3.1, T3.2/negative waydisc"
        await pilot.click("#campaign-run")
        await screen.until(pilot, lambda: "campaign failed" in screen.text(app), "the campaign end")
        text = screen.text(app)
        assert "started T3-1-front" in text and "PASS T3-1-front" in text
        assert "FAIL T3-2-left: moved 0.3 m" in text
        assert "2 of 3 passed, 1 failed" in text
        assert calls[0]["plant"] == "kinematic" and calls[0]["jobs"] == 1 and calls[0]["matrix_path"] is None
        assert calls[0]["only"] == ["T3.1", "T3.2/negative waydisc"]
        assert app.query_one("#job-progress", ProgressBar).percentage == 1.0


PROCEDURE = """
def procedure(tc, report):
    report("set the goal", 0.25)
    tc.send_and_assert("NAV_GOAL", {"x_m": 2.0, "y_m": 1.0})
    report("an arc beyond the limit is refused", 0.5)
    tc.send_and_assert("ARC_TO", {"arc_length_m": 900.0}, outcome="rejected", reason_contains="limit")
    report("{last}", 0.75)
    tc.send_and_assert("ARC_TO", {"arc_length_m": 2.0})
"""


async def test_procedure_runs_on_the_watched_link_with_its_steps(
    link: Any, screen: Any, tmp_path: Path
) -> None:
    path = tmp_path / "proc.py"
    path.write_text(PROCEDURE.replace("{last}", "a good arc"))
    bad = tmp_path / "bad.py"
    bad.write_text(
        PROCEDURE.replace("{last}", "a good arc is refused").replace(
            '{"arc_length_m": 2.0}', '{"arc_length_m": 2.0}, "rejected"'
        )
    )
    app = make_app(link, conductor_factory=lambda: Conductor(link))
    link.take_authority()
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("f7")
        app.query_one("#procedure-file", Input).value = str(path)
        await pilot.click("#procedure-run")
        await screen.until(pilot, lambda: "procedure passed" in screen.text(app), "the procedure end")
        text = screen.text(app)
        assert "set the goal" in text and "an arc beyond the limit is refused" in text
        assert [name for name, _args in link.commands] == ["NAV_GOAL", "ARC_TO", "ARC_TO"]
        assert app.query_one("#job-progress", ProgressBar).percentage == 1.0
        await pilot.pause(0.3)  # a Button ignores a click during its press animation
        app.query_one("#procedure-file", Input).value = str(bad)
        await pilot.click("#procedure-run")
        await screen.until(pilot, lambda: "procedure failed" in screen.text(app), "the failure")
        assert "CommandOutcomeError" in screen.text(app)
        await pilot.pause(0.3)
        app.query_one("#procedure-file", Input).value = str(tmp_path / "missing.py")
        await pilot.click("#procedure-run")
        # the message names the file; a long tmp path (pytest-xdist adds a folder) wraps it across rows,
        # between the panel's borders: read the screen without rows, borders and spaces
        await screen.until(pilot, lambda: "missing.py:nosuchfile" in _unwrapped(screen.text(app)),
                           "the load error")
