"""The console's event log shows each event once: a command's answer and the gateway's event about it
were both written, so every `accepted` showed twice."""

from __future__ import annotations

from typing import Any

from textual.widgets import Input

from console.app import AnswerEcho, ConsoleApp
from console.commands import load_command_specs

SIZE = (140, 44)


def make_app(link: Any) -> ConsoleApp:
    return ConsoleApp(link, load_command_specs(), endpoint="tcp/127.0.0.1:1")


def log_lines(app: ConsoleApp) -> list[str]:
    return [strip.text for strip in app.event_log.lines]


def count(app: ConsoleApp, word: str) -> int:
    return sum(word in line for line in log_lines(app))


def test_accepted_answers_are_left_to_the_gateways_event() -> None:
    echo = AnswerEcho()
    assert not echo.log_answer("accepted", "ARC_TO", "")
    assert echo.log_event({"kind": "accepted", "command_id": 1, "command": "ARC_TO"})
    assert echo.log_event({"kind": "started", "command_id": 1, "command": "ARC_TO"})


def test_a_rejection_shows_once_whichever_comes_first() -> None:
    echo = AnswerEcho()
    refusal = {"kind": "rejected", "command": "ARC_TO", "reason": "panic latched"}
    assert echo.log_answer("rejected", "ARC_TO", "panic latched")
    assert not echo.log_event(refusal)
    assert echo.log_event(refusal), "a second refusal is a second event"
    assert not echo.log_answer("rejected", "ARC_TO", "panic latched")
    assert echo.log_answer("rejected", "ARC_TO", "no command authority"), "no event will say this one"
    assert echo.log_event({"kind": "rejected", "command": "TURN_TO", "reason": "panic latched"})


async def test_an_accepted_command_and_its_event_make_one_log_line(link: Any, screen: Any) -> None:
    app = make_app(link)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("f2")
        await screen.until(pilot, lambda: "authority HELD" in screen.text(app), "authority held")
        app.query_one("#cmdline", Input).value = "ARC_TO arc_length_m=3 waydisc_m=0.5"
        await pilot.press("enter")
        await screen.until(pilot, lambda: "accepted #1" in screen.text(app), "the acceptance")
        link.feed_from_thread([], [{"kind": "accepted", "time_s": 10.0, "command_id": 1, "command": "ARC_TO",
                                    "detail": {"args": {"arc_length_m": 3.0}}},
                                   {"kind": "started", "time_s": 10.1, "command_id": 1, "command": "ARC_TO"}])
        await screen.until(pilot, lambda: count(app, "started") == 1, "the started event in the log")
        assert count(app, "accepted") == 1, log_lines(app)
        (line,) = [text for text in log_lines(app) if "accepted" in text]
        assert "10.00 s" in line and "#1 ARC_TO" in line


async def test_a_refusal_by_the_model_and_one_by_the_parser_each_show_once(link: Any, screen: Any) -> None:
    """The fake refuses as the gateway's parser does (no event); the model's refusal comes as an event."""
    app = make_app(link)
    async with app.run_test(size=SIZE) as pilot:
        app.query_one("#cmdline", Input).value = "ARC_TO arc_length_m=1"
        await pilot.press("enter")
        await screen.until(pilot, lambda: count(app, "no command authority") == 1, "the authority refusal")
        link.feed_from_thread([], [{"kind": "rejected", "time_s": 3.0, "command": "ARC_TO",
                                    "reason": "no command authority"},
                                   {"kind": "mode", "time_s": 3.1}])
        await screen.until(pilot, lambda: count(app, "mode") == 1, "the mode event in the log")
        assert count(app, "no command authority") == 1, log_lines(app)
