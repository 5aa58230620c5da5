"""The console's Procedures tab: run a procedure on the watched gateway, or the campaign, with progress.

A *procedure* is a Python file defining `procedure(tc, report)`: `tc` is a `procedures.api.Conductor`
connected to the gateway the console watches, under the console's client id (so it commands with the
console's authority), and `report(text, fraction=None)` shows a step and, if given, the fraction done
(0..1). A procedure passes when it returns and fails when it raises (a `ProcedureFailure` says what was
expected and what was seen).

The *campaign* is `procedures.campaign.run_campaign`: it starts its own emulator and gateway, so it never
disturbs the rover on the watched gateway.

Only one job runs at a time, in a worker thread; every report comes back with `call_from_thread`.
"""

from __future__ import annotations

import importlib.util
import inspect
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from rich.markup import escape
from textual import on, work
from textual.app import ComposeResult
from textual.containers import Horizontal, Vertical
from textual.widgets import Button, Input, Label, ProgressBar, RichLog, Static

from console.errors import ConsoleError

CampaignRunner = Callable[..., Any]
"""`procedures.campaign.run_campaign(matrix_path=, out_dir=, plant=, jobs=, seed=, progress=, only=)`: calls
`progress(ProgressUpdate(done, total, test_id, result))` and returns a CampaignResult with `.summary`."""

ConductorFactory = Callable[[], Any]
"""Makes a `procedures.api.Conductor` on the watched gateway; the jobs panel closes it after the run."""

ProcedureFunction = Callable[[Any, Callable[..., None]], Any]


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
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.campaign_runner = campaign_runner
        self.campaign_out = campaign_out
        self.conductor_factory = conductor_factory
        self.running: str | None = None
        """"procedure" or "campaign" while one runs, else None."""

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

    @work(thread=True, group="jobs")
    def run_procedure(self, function: ProcedureFunction, name: str) -> None:
        assert self.conductor_factory is not None

        def report(text: str, fraction: float | None = None) -> None:
            self.app.call_from_thread(self.procedure_step, str(text), fraction)

        try:
            conductor = self.conductor_factory()
        except Exception as exc:
            self.app.call_from_thread(self.finished, "procedure", False, escape(f"cannot connect: {exc}"))
            return
        try:
            function(conductor, report)
        except Exception as exc:  # AssertionError subclasses included: that is how a procedure fails
            failure = escape(f"{type(exc).__name__}: {exc}")
            self.app.call_from_thread(self.finished, "procedure", False, failure)
            return
        finally:
            conductor.close()
        self.app.call_from_thread(self.set_progress, 1, 1)
        self.app.call_from_thread(self.finished, "procedure", True, escape(name))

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

    @work(thread=True, group="jobs")
    def run_campaign(self, matrix: Path | None, plant: str, jobs: int, only: list[str] | None) -> None:
        assert self.campaign_runner is not None

        def progress(update: Any) -> None:
            self.app.call_from_thread(self.campaign_progress, update)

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
            self.app.call_from_thread(self.finished, "campaign", False, failure)
            return
        self.app.call_from_thread(self.campaign_done, result)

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
