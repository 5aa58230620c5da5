"""Quitting the console (ctrl+Q) while a job runs: it asks first, and yes stops the job before the app
returns, so nothing goes on commanding a rover once the screen, and F1 with it, is gone."""

from __future__ import annotations

import threading
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from textual.app import App, ComposeResult
from textual.widgets import Input

from console import jobs as jobs_module
from console.app import ConsoleApp
from console.commands import load_command_specs
from console.jobs import JobsPanel
from procedures.api import Conductor
from procedures.results import ProgressUpdate

SIZE = (140, 44)

GENEROUS_S = 30.0
"""A bound on joins in these tests: a safety net for a loaded machine, never a speed requirement."""

WAITING_PROCEDURE = """
from pathlib import Path

def procedure(tc, report):
    report("driving (a wait that never ends by itself)", 0.1)
    try:
        tc.wait_until("a drive that never ends", lambda: None, timeout_sim_s=1e6)
    except BaseException as exc:
        Path({out!r}).write_text(type(exc).__name__)
        raise
    Path({out!r}).write_text("the wait ended by itself")
"""


def make_app(link: Any, **kwargs: Any) -> ConsoleApp:
    return ConsoleApp(link, load_command_specs(), endpoint="tcp/127.0.0.1:1", **kwargs)


async def start_procedure(pilot: Any, app: ConsoleApp, path: Path, screen: Any) -> None:
    await pilot.press("f7")
    app.query_one("#procedure-file", Input).value = str(path)
    await pilot.click("#procedure-run")
    await screen.until(pilot, lambda: "driving" in screen.text(app), "the procedure's first step")


def _waiting_procedure_app(link: Any, tmp_path: Path) -> tuple[Path, Path, ConsoleApp]:
    """(where the procedure writes what ended its wait, the procedure file, the app holding authority)."""
    out = tmp_path / "seen.txt"
    path = tmp_path / "proc.py"
    path.write_text(WAITING_PROCEDURE.format(out=str(out)))
    app = make_app(link, conductor_factory=lambda: Conductor(link))
    link.take_authority()
    return out, path, app


async def _open_quit_dialog(pilot: Any, app: ConsoleApp, screen: Any) -> None:
    await pilot.press("ctrl+q")
    await screen.until(pilot, lambda: "A procedure is running" in screen.text(app), "the quit dialog")


async def test_quit_while_a_procedure_runs_asks_then_panics_and_ends_the_procedure(
    link: Any, screen: Any, tmp_path: Path
) -> None:
    out, path, app = _waiting_procedure_app(link, tmp_path)
    async with app.run_test(size=SIZE) as pilot:
        await start_procedure(pilot, app, path, screen)
        job = app.jobs.job
        await _open_quit_dialog(pilot, app, screen)
        assert link.panics == [] and job.alive()  # asking stops nothing
        await pilot.press("y")
        await screen.until(pilot, lambda: not app.is_running, "the app exiting")
    job.thread.join(GENEROUS_S)
    assert not job.alive()
    assert link.panics == ["console:console-test (quit while a procedure ran)"]
    assert out.read_text() == "AuthorityLostError"  # the wait ended because the job was stopped
    assert app.quit_notes[0].startswith("panic latched at t 12.5 s")
    assert not app.job_left_running()


async def test_quit_cancelled_keeps_the_procedure_running_and_f1_works_in_the_dialog(
    link: Any, screen: Any, tmp_path: Path
) -> None:
    out, path, app = _waiting_procedure_app(link, tmp_path)
    async with app.run_test(size=SIZE) as pilot:
        await start_procedure(pilot, app, path, screen)
        await _open_quit_dialog(pilot, app, screen)
        await pilot.press("f1")
        await screen.until(pilot, lambda: link.panics == ["console:console-test"], "F1 in the dialog")
        await pilot.press("n")
        await screen.until(pilot, lambda: "quit cancelled" in screen.text(app), "the cancellation")
        assert app.is_running and app.jobs.active_job() == "procedure" and not out.exists()
        await pilot.press("ctrl+q", "y")
        await screen.until(pilot, lambda: not app.is_running, "the app exiting")
    app.jobs.job.thread.join(GENEROUS_S)
    assert out.read_text() == "AuthorityLostError"


async def test_quit_with_no_job_exits_at_once(link: Any, screen: Any) -> None:
    app = make_app(link)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("ctrl+q")
        await screen.until(pilot, lambda: not app.is_running, "the app exiting")
    assert link.panics == [] and app.quit_notes == []


async def test_quit_does_not_wait_for_a_procedure_that_ignores_the_stop(link: Any, screen: Any) -> None:
    """A procedure blocked where nothing can reach it (a sleep): the panic still goes, the app returns
    after the bounded wait with the procedure still blocked, and its next report raises JobStopped."""
    release = threading.Event()
    seen: list[str] = []

    def procedure(tc: Any, report: Any) -> None:
        report("step 1")
        release.wait(GENEROUS_S)
        try:
            report("step 2")
        except BaseException as exc:
            seen.append(type(exc).__name__)
            raise
        seen.append("step 2 reported")

    app = make_app(link, conductor_factory=lambda: SimpleNamespace(close=lambda: None))
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("f7")
        app.jobs.stop_wait_s = 0.2
        app.jobs.running = "procedure"
        job = app.jobs.run_procedure(procedure, "blocked")
        await screen.until(pilot, lambda: "step 1" in screen.text(app), "the first step")
        await pilot.press("ctrl+q", "y")
        await screen.until(pilot, lambda: not app.is_running, "the app exiting")
    assert job.alive() and not release.is_set()  # the app returned without the job ending on its own
    assert app.job_left_running()
    assert link.panics == ["console:console-test (quit while a procedure ran)"]
    assert "did not end within 0.2 s" in app.quit_notes[-1]
    release.set()
    job.thread.join(GENEROUS_S)
    assert seen == ["JobStopped"]


async def test_quit_while_a_campaign_runs_stops_its_stacks_and_its_workers_end_quietly(
    link: Any, screen: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The stand-in campaign has a worker thread, as the real one does: it runs until its stack stops
    (here: until stop_all_stacks is called), then reports the result. That report must not raise on
    the worker (a traceback) nor reach the screen that is going."""
    stacks_stopped = threading.Event()
    reasons: list[str] = []
    worker_errors: list[BaseException] = []

    def fake_stop_all_stacks(reason: str) -> int:
        reasons.append(reason)
        stacks_stopped.set()
        return 2

    monkeypatch.setattr(jobs_module, "stop_all_stacks", fake_stop_all_stacks)

    def runner(**kwargs: Any) -> SimpleNamespace:
        progress = kwargs["progress"]

        def worker() -> None:
            try:
                progress(ProgressUpdate(0, 5, "T3-1-front"))
                stacks_stopped.wait(GENEROUS_S)
                failed = SimpleNamespace(passed=False, reason="stack gone")
                progress(ProgressUpdate(1, 5, "T3-1-front", failed))
            except BaseException as exc:
                worker_errors.append(exc)

        thread = threading.Thread(target=worker, name="campaign-worker-1", daemon=True)
        thread.start()
        thread.join()
        return SimpleNamespace(summary={"total": 5, "passed": 0, "failed": 1})

    app = make_app(link, campaign_runner=runner)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.press("f7")
        await pilot.click("#campaign-run")
        await screen.until(pilot, lambda: "started T3-1-front" in screen.text(app), "the first test")
        job = app.jobs.job
        await pilot.press("ctrl+q")
        await screen.until(pilot, lambda: "A campaign is running" in screen.text(app), "the quit dialog")
        assert reasons == []
        await pilot.press("y")
        await screen.until(pilot, lambda: not app.is_running, "the app exiting")
    job.thread.join(GENEROUS_S)
    assert not job.alive()
    assert len(reasons) == 1 and "quit" in reasons[0]
    assert worker_errors == []
    assert link.panics == []  # the campaign drives its own stacks, not the watched rover
    assert app.quit_notes[0] == "campaign stopped: 2 stack(s) stopped, no report written"


class PanelOnly(App[None]):
    """The jobs panel alone, exited with App.exit() rather than the console's quit: the way out that
    asks nothing must still stop the job."""

    def __init__(self, factory: Any, panic: Any) -> None:
        super().__init__()
        self.factory, self.panic = factory, panic

    def compose(self) -> ComposeResult:
        yield JobsPanel(None, Path("unused"), self.factory, panic=self.panic, id="jobs")


async def test_app_exit_by_another_way_still_stops_the_procedure(
    link: Any, screen: Any, tmp_path: Path
) -> None:
    out = tmp_path / "seen.txt"
    path = tmp_path / "proc.py"
    path.write_text(WAITING_PROCEDURE.format(out=str(out)))
    panics: list[str] = []
    app = PanelOnly(lambda: Conductor(link), lambda: panics.append("panic") or {"status": "latched"})
    async with app.run_test(size=SIZE) as pilot:
        panel = app.query_one(JobsPanel)
        panel.running = "procedure"
        job = panel.run_procedure(jobs_module.load_procedure(path), str(path))
        await screen.until(pilot, lambda: "driving" in screen.text(app), "the procedure's first step")
        app.exit()
    job.thread.join(GENEROUS_S)
    assert not job.alive()
    assert panics == ["panic"]
    assert out.read_text() == "AuthorityLostError"
    assert panel.stop_notes[0] == "panic latched"
