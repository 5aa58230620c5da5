"""The console's Procedures tab: run a procedure on the watched gateway, or the campaign, with progress.

A *procedure* is a Python file defining `procedure(tc, report)`: `tc` is a `procedures.api.Conductor`
connected to the gateway the console watches, under the console's client id (so it commands with the
console's authority), and `report(text, fraction=None)` shows a step and, if given, the fraction done
(0..1). A procedure passes when it returns and fails when it raises (a `ProcedureFailure` says what was
expected and what was seen).

The *campaign* is `procedures.campaign.run_campaign`: it starts its own emulator and gateway, so it never
disturbs the rover on the watched gateway.

Only one job runs at a time, in a thread of its own (a daemon, not Textual's worker pool, which the app
waits for on exit); every report comes back with `call_from_thread`.

Quitting while a job runs stops it first (`JobsPanel.stop_job`), with the mechanisms that already stop
these jobs elsewhere: a procedure gets a panic stop on the watched gateway (as F1 sends), its waits end
at once with AuthorityLostError (the console's authority, which it commands with, goes on quit) and its
next `report` raises `JobStopped`; a campaign's stacks are stopped by `gateway.stack.stop_all_stacks`
(as SIGINT does in `vstb campaign`: each gateway sends zero setpoints as it stops) and its progress
calls from then on show nothing. The console then waits up to `JOB_STOP_WAIT_S` for the job's thread.
"""

from __future__ import annotations

import importlib.util
import inspect
import signal
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.markup import escape
from textual import on
from textual.app import ComposeResult
from textual.containers import Horizontal, Vertical
from textual.widgets import Button, Input, Label, ProgressBar, RichLog, Static

from console.errors import ConsoleError
from gateway.stack import stop_all_stacks
from procedures.interrupt import Interrupted

CampaignRunner = Callable[..., Any]
"""`procedures.campaign.run_campaign(matrix_path=, out_dir=, plant=, jobs=, seed=, progress=, only=)`: calls
`progress(ProgressUpdate(done, total, test_id, result))` and returns a CampaignResult with `.summary`."""

ConductorFactory = Callable[[], Any]
"""Makes a `procedures.api.Conductor` on the watched gateway; the jobs panel closes it after the run."""

ProcedureFunction = Callable[[Any, Callable[..., None]], Any]

PanicSender = Callable[[], Any]
"""Latches the panic stop on the watched gateway (the console's F1 query) and returns its answer."""

JOB_STOP_WAIT_S = 3.0
"""How long (wall s) stopping a job waits for its thread to end before the console exits without it: a
procedure's waits end within a poll, a query within its timeout; a campaign test whose stack was stopped
under it can take its wait's stall net (20 s) to notice, and is not waited for."""


class JobStopped(Interrupted):
    """The console stopped the job (the operator quit): raised in a procedure at its next `report`.

    An `Interrupted` (a BaseException, like KeyboardInterrupt), so no `except Exception` in a procedure
    takes it for a failed step and carries on.
    """

    def __init__(self, reason: str) -> None:
        super().__init__(signal.SIGTERM)
        self.reason = reason
        self.args = (reason,)


@dataclass
class Job:
    """One running job: its thread, and what stopping it needs."""

    kind: str
    """"procedure" or "campaign"."""
    thread: threading.Thread | None = None
    stopping: threading.Event = field(default_factory=threading.Event)
    """Set by `JobsPanel.stop_job`: the job shows nothing more and a procedure's next report raises."""
    reason: str = ""
    conductor: Any = None
    """The procedure's Conductor once it is connected."""

    def alive(self) -> bool:
        return self.thread is not None and self.thread.is_alive()


class ProcedureLoadError(ConsoleError, ValueError):
    """The procedure file cannot be run; the message names the file and what is missing."""


def load_procedure(path: Path) -> ProcedureFunction:
    """Import `path` and return its `procedure(tc, report)`; ProcedureLoadError if it has none."""
    if not path.is_file():
        raise ProcedureLoadError(f"{path}: no such file")
    spec = importlib.util.spec_from_file_location(f"vstb_console_procedure_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise ProcedureLoadError(f"{path}: not a Python file")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as exc:
        raise ProcedureLoadError(f"{path}: import failed: {type(exc).__name__}: {exc}") from exc
    function = getattr(module, "procedure", None)
    if not callable(function):
        raise ProcedureLoadError(f"{path}: defines no procedure(tc, report) function")
    if len(inspect.signature(function).parameters) != 2:
        raise ProcedureLoadError(f"{path}: procedure must take two arguments (tc, report)")
    return function


def describe_update(update: Any) -> tuple[int | None, int | None, str]:
    """(done, total, log line in markup) from a `procedures.campaign.ProgressUpdate`.

    The campaign sends one when a test starts (`result` None) and one when it ends.
    """
    done = getattr(update, "done", None)
    total = getattr(update, "total", None)
    test_id = escape(str(getattr(update, "test_id", "?")))
    result = getattr(update, "result", None)
    if result is None:
        return done, total, f"started {test_id}"
    if getattr(result, "passed", False):
        return done, total, f"[green]PASS[/] {test_id}"
    return done, total, f"[red]FAIL[/] {test_id}: {escape(str(getattr(result, 'reason', '')))}"


def summary_of(result: Any) -> Mapping[str, Any] | None:
    """The `{"total", "passed", "failed"}` summary of a CampaignResult (or of a report dict)."""
    summary = result.get("summary") if isinstance(result, Mapping) else getattr(result, "summary", None)
    return summary if isinstance(summary, Mapping) else None


class JobsPanel(Vertical):
    """The Procedures tab: two forms, one progress bar, a status line and a log."""

    def __init__(
        self,
        campaign_runner: CampaignRunner | None,
        campaign_out: Path,
        conductor_factory: ConductorFactory | None,
        panic: PanicSender | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.campaign_runner = campaign_runner
        self.campaign_out = campaign_out
        self.conductor_factory = conductor_factory
        self.panic = panic
        """How stopping a procedure latches the panic stop (the console's link); None: the procedure's
        own conductor's `panic`."""
        self.running: str | None = None
        """"procedure" or "campaign" while one runs, else None."""
        self.job: Job | None = None
        """The latest job started (its thread may have ended)."""
        self.stop_wait_s = JOB_STOP_WAIT_S
        self.stop_notes: list[str] = []
        """What stopping a job did (the panic's answer, stacks stopped, a thread left running)."""

    def compose(self) -> ComposeResult:
        yield Label("Procedure on this gateway: a .py file defining procedure(tc, report)")
        with Horizontal(classes="job-form"):
            yield Input(placeholder="procedure file", id="procedure-file")
            yield Button("Run procedure", id="procedure-run", variant="warning")
        yield Label("Campaign: the V&V matrix on its own emulator + gateway (not this gateway)")
        with Horizontal(classes="job-form"):
            yield Input(placeholder="matrix file (empty: the default matrix)", id="campaign-matrix")
            yield Input(value="kinematic", placeholder="plant: physics | kinematic", id="campaign-plant")
            yield Input(value="1", placeholder="jobs", id="campaign-jobs")
            yield Button("Run campaign", id="campaign-run", variant="warning")
        yield Input(
            placeholder="only these scenario or test ids, comma-separated (e.g. T3.4, T4.2/negative waydisc)",
            id="campaign-only",
        )
        yield ProgressBar(total=None, show_eta=True, id="job-progress")
        yield Static("nothing run yet", id="job-status")
        yield RichLog(id="job-log", markup=True, wrap=True, max_lines=5000)

    # ---- shared ------------------------------------------------------------------------

    def note(self, text: str) -> None:
        """One line in the job log (Rich markup)."""
        self.query_one("#job-log", RichLog).write(text)

    def set_status(self, text: str) -> None:
        self.query_one("#job-status", Static).update(text)

    def set_progress(self, done: float | None, total: float | None) -> None:
        self.query_one("#job-progress", ProgressBar).update(total=total, progress=done or 0)

    def can_start(self) -> bool:
        if self.running is not None:
            self.note(f"[yellow]a {self.running} is already running[/]")
            return False
        return True

    def finished(self, what: str, passed: bool, text: str) -> None:
        self.running = None
        colour = "green" if passed else "red"
        self.set_status(f"{what} [b {colour}]{'passed' if passed else 'failed'}[/]: {text}")
        self.note(f"[b {colour}]{what} {'passed' if passed else 'failed'}[/]: {text}")

    # ---- the job thread, and stopping it ---------------------------------------------

    def start_job(self, kind: str, body: Callable[..., None], *args: Any) -> Job:
        """Run `body(job, *args)` in a daemon thread of its own: not in Textual's worker pool, which the
        app waits for on exit, so quitting never waits on a job that does not end."""
        self.running = kind
        job = Job(kind)
        job.thread = threading.Thread(target=body, args=(job, *args), name=f"console-{kind}", daemon=True)
        self.job = job
        job.thread.start()
        return job

    def to_ui(self, job: Job, callback: Callable[..., Any], *args: Any) -> None:
        """`callback(*args)` on the UI thread, from the job's; nothing once the job is being stopped (the
        app is going) or the app is gone."""
        if job.stopping.is_set():
            return
        try:
            self.app.call_from_thread(callback, *args)
        except Exception:  # the app stopped running under us: there is nothing to show it on
            job.stopping.set()

    def active_job(self) -> str | None:
        """"procedure" or "campaign" while a job's thread runs and no one stopped it, else None."""
        job = self.job
        return job.kind if job is not None and job.alive() and not job.stopping.is_set() else None

    def stop_job(self, reason: str) -> list[str]:
        """Stop the running job so that nothing it started moves a rover; one line per thing done (none
        when no job runs, or it is being stopped already). Blocking (a query, stack stops): call it off
        the UI thread, or on the way out.

        A procedure: the panic stop latches on the watched gateway; its waits end at once (its client's
        authority is revoked, `GroundClient.revoke_authority`: the console's authority, which it
        commands with, is released on quit);
        its next `report` raises JobStopped. A campaign: every stack of this process is stopped (and no
        new one may start, `stop_all_stacks`), which stops the campaign's tests; its progress calls show
        nothing from now on (they run on its workers, where an exception would only be a traceback).
        """
        job = self.job
        if job is None or not job.alive() or job.stopping.is_set():
            return []
        job.reason = reason
        job.stopping.set()
        if job.kind == "campaign":
            stopped = stop_all_stacks(f"the console stopped its campaign: {reason}")
            return [f"campaign stopped: {stopped} stack(s) stopped, no report written"]
        lines = [self._panic_for_stop(job)]
        conductor = job.conductor
        client = getattr(conductor, "client", None)
        if client is not None:
            client.revoke_authority(f"{reason}: the console's command authority is being released")
        return [*lines, "procedure stopped"]

    def _panic_for_stop(self, job: Job) -> str:
        panic = self.panic
        if panic is None:
            conductor_panic = getattr(job.conductor, "panic", None)
            if conductor_panic is None:
                return "no panic sent: no connection to the gateway yet"
            panic = lambda: conductor_panic("console: procedure stopped")  # noqa: E731
        try:
            answer = panic()
        except Exception as exc:
            return f"PANIC NOT ANSWERED: {exc}"
        status = answer.get("status", "?") if isinstance(answer, Mapping) else answer
        time_s = answer.get("time_s") if isinstance(answer, Mapping) else None
        return f"panic {status}" + (f" at t {time_s} s" if time_s is not None else "")

    def wait_job(self, timeout_s: float | None = None) -> bool:
        """Wait up to `timeout_s` (default `stop_wait_s`) for the job's thread; whether it has ended."""
        job = self.job
        if job is None or job.thread is None:
            return True
        job.thread.join(self.stop_wait_s if timeout_s is None else timeout_s)
        return not job.thread.is_alive()

    def job_left_running(self) -> bool:
        """A stopped job's thread is still running (it did not end within the wait)."""
        job = self.job
        return job is not None and job.stopping.is_set() and job.alive()

    def stop_and_wait(self, reason: str) -> list[str]:
        """`stop_job`, then `wait_job`; what was done, also kept in `stop_notes`."""
        notes = self.stop_job(reason)
        if notes and not self.wait_job():
            notes.append(f"its thread did not end within {self.stop_wait_s:g} s of being stopped; "
                         "the console exits without it")
        self.stop_notes += notes
        return notes

    def on_unmount(self) -> None:
        """The app is going by a way that did not stop the job first (`App.exit` from elsewhere): stop it
        now, as quitting does, and give its thread the same wait."""
        self.stop_and_wait("the console closed")

    # ---- a procedure on the watched gateway --------------------------------------------

    @on(Button.Pressed, "#procedure-run")
    def start_procedure(self) -> None:
        if not self.can_start():
            return
        if self.conductor_factory is None:
            self.note("[red]this console was started without a conductor for procedures[/]")
            return
        path_text = self.query_one("#procedure-file", Input).value.strip()
        if not path_text:
            self.note("[red]give the procedure file first[/]")
            return
        try:
            function = load_procedure(Path(path_text).expanduser())
        except ProcedureLoadError as exc:
            self.note(f"[red]{escape(str(exc))}[/]")
            return
        self.running = "procedure"
        self.set_progress(0, None)
        self.set_status(f"procedure {escape(path_text)} running")
        self.note(f"procedure {escape(path_text)} started")
        self.run_procedure(function, path_text)

    def run_procedure(self, function: ProcedureFunction, name: str) -> Job:
        """Run `function(tc, report)` in the job thread; the Job."""
        return self.start_job("procedure", self._procedure_body, function, name)

    def _procedure_body(self, job: Job, function: ProcedureFunction, name: str) -> None:
        assert self.conductor_factory is not None

        def report(text: str, fraction: float | None = None) -> None:
            if job.stopping.is_set():
                raise JobStopped(job.reason)
            self.to_ui(job, self.procedure_step, str(text), fraction)

        try:
            conductor = self.conductor_factory()
        except Exception as exc:
            self.to_ui(job, self.finished, "procedure", False, escape(f"cannot connect: {exc}"))
            return
        job.conductor = conductor  # before the check: stop_job sets the flag, then looks at this
        try:
            if job.stopping.is_set():
                raise JobStopped(job.reason)
            function(conductor, report)
        except JobStopped:
            return
        except Exception as exc:  # AssertionError subclasses included: that is how a procedure fails
            failure = escape(f"{type(exc).__name__}: {exc}")
            self.to_ui(job, self.finished, "procedure", False, failure)
            return
        finally:
            conductor.close()
        self.to_ui(job, self.set_progress, 1, 1)
        self.to_ui(job, self.finished, "procedure", True, escape(name))

    def procedure_step(self, text: str, fraction: float | None) -> None:
        if fraction is not None:
            self.set_progress(max(0.0, min(1.0, fraction)) * 100.0, 100.0)
        self.set_status(f"procedure: {escape(text)}")
        self.note(escape(text))

    # ---- the campaign ------------------------------------------------------------------

    @on(Button.Pressed, "#campaign-run")
    def start_campaign(self) -> None:
        if not self.can_start():
            return
        if self.campaign_runner is None:
            self.note("[red]this console was started without a campaign runner[/]")
            return
        matrix_text = self.query_one("#campaign-matrix", Input).value.strip()
        plant = self.query_one("#campaign-plant", Input).value.strip() or "kinematic"
        jobs_text = self.query_one("#campaign-jobs", Input).value.strip() or "1"
        only_text = self.query_one("#campaign-only", Input).value
        only = [item.strip() for item in only_text.split(",") if item.strip()] or None
        if plant not in ("physics", "kinematic"):
            self.note(f"[red]plant must be physics or kinematic, not {escape(plant)}[/]")
            return
        try:
            jobs = max(1, int(jobs_text))
        except ValueError:
            self.note(f"[red]jobs must be a whole number, not {escape(jobs_text)}[/]")
            return
        self.running = "campaign"
        self.set_progress(0, None)
        self.set_status("campaign starting")
        scope = f", only {escape(', '.join(only))}" if only else ""
        self.note(
            f"campaign started: plant {plant}, jobs {jobs}{scope}, out {escape(str(self.campaign_out))}"
        )
        self.run_campaign(Path(matrix_text).expanduser() if matrix_text else None, plant, jobs, only)

    def run_campaign(self, matrix: Path | None, plant: str, jobs: int, only: list[str] | None) -> Job:
        """Run the campaign runner in the job thread; the Job."""
        return self.start_job("campaign", self._campaign_body, matrix, plant, jobs, only)

    def _campaign_body(
        self, job: Job, matrix: Path | None, plant: str, jobs: int, only: list[str] | None
    ) -> None:
        assert self.campaign_runner is not None

        def progress(update: Any) -> None:  # on the campaign's worker threads: it must never raise
            self.to_ui(job, self.campaign_progress, update)

        try:
            result = self.campaign_runner(
                matrix_path=matrix,
                out_dir=self.campaign_out,
                plant=plant,
                jobs=jobs,
                seed=0,
                progress=progress,
                only=only,
            )
        except Exception as exc:
            failure = escape(f"{type(exc).__name__}: {exc}")
            self.to_ui(job, self.finished, "campaign", False, failure)
            return
        self.to_ui(job, self.campaign_done, result)

    def campaign_progress(self, update: Any) -> None:
        done, total, line = describe_update(update)
        if isinstance(done, int) and isinstance(total, int) and total > 0:
            self.set_progress(done, total)
            self.set_status(f"campaign: {done} of {total} tests done")
        self.note(line)

    def campaign_done(self, result: Any) -> None:
        summary = summary_of(result)
        if summary is None:
            self.finished("campaign", False, escape(f"no summary in the result {result!r}"))
            return
        failed = summary.get("failed")
        text = f"{summary.get('passed')} of {summary.get('total')} passed, {failed} failed"
        self.finished("campaign", failed == 0, escape(f"{text}; report in {self.campaign_out}"))
