"""`vstb console`: the test conductor's live console (Textual), on the gateway's zenoh interface.

One screen for a shift, in the spirit of MAVProxy's console and F Prime's GDS: the onboard
pose and goal with a top-down plot, the actuators, the active command and queue, modes,
faults, the umbilical, wear counters and the event log, over a command line with completion
and argument help. F1 is the panic stop from anywhere (a priority binding, no confirmation);
reset asks first. A second tab runs a procedure on this gateway, or the campaign, with progress.

Threads: zenoh delivers telemetry and events on its own threads, every tick (hundreds a second
in lockstep). Those callbacks only store into a `FeedBuffer` under a lock; a UI timer redraws
from it at `REDRAW_S`, so the screen never falls behind the feed. Every blocking query
(command, authority, panic, reset, procedures, the campaign) runs in a worker thread and hands its answer
back with `call_from_thread`.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from rich.markup import escape
from textual import on, work
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Grid, Horizontal, Vertical
from textual.screen import ModalScreen
from textual.suggester import Suggester
from textual.widgets import (
    Button,
    Footer,
    Input,
    Label,
    ProgressBar,
    RichLog,
    Static,
    TabbedContent,
    TabPane,
)

from console import panels
from console.commands import (
    CommandHelp,
    CommandLineError,
    complete,
    describe_line,
    parse_command_line,
)
from console.jobs import CampaignRunner, ConductorFactory, JobsPanel
from console.plot import render_track

REDRAW_S = 0.1
"""Wall-clock interval of panel redraws (10 Hz): telemetry may come far faster in lockstep."""

TRACK_STEP_M = 0.01
"""A new track point is kept once the rover has moved this far from the last one (m)."""

TRACK_POINTS = 20000
"""Track points kept for the plot (the oldest drop off)."""

STALE_TELEMETRY_S = 2.0
"""Wall-clock silence after which the status bar says telemetry stopped."""

PLOT_WIDTH = 44
PLOT_HEIGHT = 13


class GroundLink(Protocol):
    """What the console needs of `procedures.client.GroundClient` (a fake stands in for it in tests)."""

    client_id: str

    def take_authority(self) -> Any: ...
    def release_authority(self) -> Any: ...
    def command(self, name: str, args: dict[str, Any] | None = None) -> Any: ...
    def panic(self, source: str = "") -> dict[str, Any]: ...
    def reset(self) -> dict[str, Any]: ...
    def status(self) -> dict[str, Any]: ...
    def on_telemetry(self, callback: Callable[[dict[str, Any]], None]) -> None: ...
    def on_event(self, callback: Callable[[dict[str, Any]], None]) -> None: ...
    def on_authority_lost(self, callback: Callable[[str], None]) -> None: ...
    def check_authority(self) -> None: ...
    def close(self) -> None: ...


@dataclass(frozen=True)
class FeedSnapshot:
    """What the redraw takes from the feed: the present, plus what accumulated since the last take."""

    version: int
    """Counts telemetry objects received; unchanged means nothing new to draw."""
    telemetry: dict[str, Any]
    track: list[tuple[float, float]]
    events: list[dict[str, Any]]
    """Every event since the previous snapshot, oldest first."""
    last_wall: float
    """time.monotonic() of the latest telemetry (0 before the first)."""
    waydisc_m: float | None
    """The waydisc of the current goal: the active command's, or the last one seen with this goal."""


class AnswerEcho:
    """Keeps a command's answer and the gateway's event about it to one line in the event log.

    The gateway answers a command at once (accepted #ID, or rejected: REASON) and also publishes
    events: an `accepted` event for every command its model accepts, a `rejected` event for each
    command the model itself refuses (a refusal by the request parser or the authority check has
    none). Writing both the answer and the event showed every acceptance twice. So the log is
    the gateway's events: an accepted answer is never logged (its event comes with the sim time),
    and a rejected answer is logged only if the same rejection (command, reason) has not come as
    an event, which is then not logged when it comes after. UI thread only.
    """

    KEEP = 64
    """Unmatched rejections remembered each way (the oldest are forgotten)."""

    def __init__(self) -> None:
        self._answered: deque[tuple[str, str]] = deque(maxlen=self.KEEP)
        self._published: deque[tuple[str, str]] = deque(maxlen=self.KEEP)

    def log_answer(self, status: str, command: str, reason: str) -> bool:
        """Whether the event log should show this answer to `command`."""
        if status == "accepted":
            return False
        key = (command, reason)
        if key in self._published:
            self._published.remove(key)
            return False
        self._answered.append(key)
        return True

    def log_event(self, event: Mapping[str, Any]) -> bool:
        """Whether the event log should show this gateway event."""
        if event.get("kind") != "rejected":
            return True
        key = (str(event.get("command") or ""), str(event.get("reason") or ""))
        if key in self._answered:
            self._answered.remove(key)
            return False
        self._published.append(key)
        return True


class FeedBuffer:
    """Telemetry and events as the zenoh threads deliver them, waiting for the next redraw.

    Only the latest telemetry is kept (a redraw shows the present), but every event is kept
    for the log, the track keeps a point every `TRACK_STEP_M`, and the waydisc of a command
    is remembered for its goal after it ends, so none of these depends on when redraws fall.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._telemetry: dict[str, Any] = {}
        self._version = 0
        self._events: deque[dict[str, Any]] = deque()
        self._track: deque[tuple[float, float]] = deque(maxlen=TRACK_POINTS)
        self._last_wall = 0.0
        self._waydisc: tuple[tuple[float, float], float] | None = None
        self.received = 0

    def push_telemetry(self, telemetry: dict[str, Any]) -> None:
        """Called on a zenoh thread for every tick."""
        pose = panels.pose_of(telemetry)
        goal = panels.goal_of(telemetry)
        waydisc = panels.waydisc_of(telemetry)
        with self._lock:
            self._telemetry = telemetry
            self._version += 1
            self.received += 1
            self._last_wall = time.monotonic()
            if goal is not None and waydisc is not None:
                self._waydisc = (goal, waydisc)
            if pose is not None:
                if not self._track:
                    self._track.append((pose[0], pose[1]))
                else:
                    last = self._track[-1]
                    if (pose[0] - last[0]) ** 2 + (pose[1] - last[1]) ** 2 >= TRACK_STEP_M**2:
                        self._track.append((pose[0], pose[1]))

    def push_event(self, event: dict[str, Any]) -> None:
        """Called on a zenoh thread for every event."""
        with self._lock:
            self._events.append(event)

    def snapshot(self) -> FeedSnapshot:
        """Take the present state and the events queued since the previous snapshot."""
        with self._lock:
            events = list(self._events)
            self._events.clear()
            goal = panels.goal_of(self._telemetry)
            waydisc = self._waydisc[1] if self._waydisc is not None and self._waydisc[0] == goal else None
            return FeedSnapshot(
                self._version, self._telemetry, list(self._track), events, self._last_wall, waydisc
            )

    def clear_track(self) -> None:
        with self._lock:
            self._track.clear()


class CommandSuggester(Suggester):
    """Inline completion of command names and argument names from the command specs."""

    def __init__(self, commands: Mapping[str, CommandHelp]) -> None:
        super().__init__(use_cache=False, case_sensitive=True)
        self.commands = commands

    async def get_suggestion(self, value: str) -> str | None:
        return complete(value, self.commands)


class CommandInput(Input):
    """The command line: Tab takes the completion instead of moving focus (Right at the end also does).

    Tab computes the completion itself rather than taking the ghost text, which the suggester
    delivers asynchronously: a fast typist's Tab must not race it.
    """

    BINDINGS = [Binding("tab", "accept_completion", "Complete", show=False, priority=True)]

    def __init__(self, commands: Mapping[str, CommandHelp], **kwargs: Any) -> None:
        super().__init__(suggester=CommandSuggester(commands), **kwargs)
        self.commands = commands

    def action_accept_completion(self) -> None:
        completion = complete(self.value, self.commands)
        if completion is not None and len(completion) > len(self.value):
            self.value = completion
            self.cursor_position = len(self.value)


class Confirm(ModalScreen[bool]):
    """Asks a yes/no question: `y` or the yes button says yes; `n`, Escape or Enter (the Cancel button has
    the focus) says no. F1 still panics while it is open (the app's priority binding)."""

    BINDINGS = [Binding("y", "answer(True)", "Yes"), Binding("n,escape", "answer(False)", "No")]

    QUESTION = ""
    YES = "Yes (y)"

    def compose(self) -> ComposeResult:
        with Vertical(id="confirm-box"):
            yield Label(self.QUESTION, id="confirm-text")
            with Horizontal(id="confirm-buttons"):
                yield Button(self.YES, variant="error", id="confirm-yes")
                yield Button("Cancel (n)", variant="primary", id="confirm-no")

    def on_mount(self) -> None:
        self.query_one("#confirm-no", Button).focus()

    @on(Button.Pressed, "#confirm-yes")
    def yes(self) -> None:
        self.dismiss(True)

    @on(Button.Pressed, "#confirm-no")
    def no(self) -> None:
        self.dismiss(False)

    def action_answer(self, answer: bool) -> None:
        self.dismiss(answer)


class ConfirmReset(Confirm):
    """Asks before a reset: a reset clears the panic latch, and the rover may then be commanded again."""

    QUESTION = "Reset the gateway? This clears the panic latch and the faults."
    YES = "Reset (y)"


QUIT_WHILE = {
    "procedure": "A procedure is running on this gateway. Quit? The console first sends a panic stop "
    "and stops the procedure.",
    "campaign": "A campaign is running. Quit? The console first stops its stacks (no report is written).",
}


class ConfirmQuit(Confirm):
    """Asks before quitting while a job runs: yes stops the job first (JobsPanel.stop_job)."""

    YES = "Stop it and quit (y)"

    def __init__(self, job: str) -> None:
        super().__init__()
        self.QUESTION = QUIT_WHILE.get(job, f"A {job} is running. Quit? The console stops it first.")


class ConsoleApp(App[int]):
    """The test conductor console on one gateway, through one GroundLink."""

    CSS_PATH = "styles.tcss"
    TITLE = "VSTB console"
    ENABLE_COMMAND_PALETTE = False

    BINDINGS = [
        Binding("f1", "panic", "PANIC", priority=True),
        Binding("f2", "take_authority", "Take authority", priority=True),
        Binding("f3", "release_authority", "Release", priority=True),
        Binding("f5", "reset", "Reset...", priority=True),
        Binding("f6", "show_tab('live')", "Live", priority=True),
        Binding("f7", "show_tab('procedures')", "Procedures", priority=True),
        Binding("ctrl+l", "clear_track", "Clear track", priority=True),
        Binding("ctrl+q", "quit", "Quit", priority=True),
    ]

    def __init__(
        self,
        link: GroundLink,
        commands: Mapping[str, CommandHelp],
        endpoint: str = "",
        campaign_runner: CampaignRunner | None = None,
        campaign_out: Path | None = None,
        conductor_factory: ConductorFactory | None = None,
    ) -> None:
        super().__init__()
        self.link = link
        self.commands = commands
        self.endpoint = endpoint
        self.campaign_runner = campaign_runner
        self.campaign_out = campaign_out or Path("runs") / "console-campaign"
        self.conductor_factory = conductor_factory
        self.feed = FeedBuffer()
        self.echo = AnswerEcho()
        self.authority = "not held"
        self.last_reply = ""
        self.panic_note = ""
        self._drawn_version = -1
        self.telemetry: dict[str, Any] = {}
        self.redraws = 0
        """Panel redraws so far (one per new telemetry at most once per REDRAW_S, not one per tick)."""
        self.quitting = False

    # ---- layout ---------------------------------------------------------------------

    def compose(self) -> ComposeResult:
        yield Static("", id="statusbar")
        with TabbedContent(initial="live", id="tabs"):
            with TabPane("Live (F6)", id="live"), Grid(id="panels"):
                yield Static("", id="pose", classes="panel")
                yield Static("", id="plot", classes="panel")
                yield Static("", id="actuators", classes="panel")
                with Vertical(id="command-panel", classes="panel"):
                    yield Static("", id="active")
                    yield ProgressBar(total=100, show_eta=False, id="progress")
                yield Static("", id="mode", classes="panel")
                yield Static("", id="umbilical", classes="panel")
                yield Static("", id="wear", classes="panel")
                yield RichLog(id="events", classes="panel", markup=True, wrap=False, max_lines=2000)
            with TabPane("Procedures (F7)", id="procedures"):
                yield JobsPanel(
                    self.campaign_runner,
                    self.campaign_out,
                    self.conductor_factory,
                    panic=lambda: self.panic_now("quit while a procedure ran"),
                    id="jobs",
                )
        yield CommandInput(
            self.commands,
            placeholder="command, e.g. ARC_TO arc_length_m=3 waydisc_m=0.5   (Tab completes)",
            id="cmdline",
        )
        yield Static(describe_line("", self.commands), id="cmdhelp")
        yield Static("", id="reply")
        yield Footer()

    def on_mount(self) -> None:
        # Kept as attributes: `App.query_one` searches the top screen (the reset dialog while it is open).
        self.home = self.screen
        self.statusbar = self.query_one("#statusbar", Static)
        self.cmdline = self.query_one("#cmdline", CommandInput)
        self.reply_line = self.query_one("#reply", Static)
        self.event_log = self.query_one("#events", RichLog)
        self.panel = {
            name: self.query_one(f"#{name}", Static)
            for name in ("pose", "plot", "actuators", "active", "mode", "umbilical", "wear")
        }
        self.progress_bar = self.query_one("#progress", ProgressBar)
        self.jobs = self.query_one("#jobs", JobsPanel)
        self.border_titles()
        self.link.on_telemetry(self.feed.push_telemetry)
        self.link.on_event(self.feed.push_event)
        self.set_interval(REDRAW_S, self.redraw)
        self.redraw()
        self.fetch_status()
        self.cmdline.focus()

    def border_titles(self) -> None:
        titles = {
            "pose": "Onboard pose & goal (site frame)",
            "plot": "Track, top-down (N up, E right)",
            "actuators": "Actuators",
            "command-panel": "Command & queue",
            "mode": "Mode & faults",
            "umbilical": "Umbilical",
            "wear": "Wear counters",
            "events": "Event log",
        }
        for widget_id, title in titles.items():
            self.home.query_one(f"#{widget_id}").border_title = title

    # ---- redraw (UI thread, on the timer) -------------------------------------------

    def redraw(self) -> None:
        """Draw the panels from the latest telemetry and append the events that came since."""
        feed = self.feed.snapshot()
        for event in feed.events:
            if self.echo.log_event(event):
                self.event_log.write(panels.event_line(event))
            if event.get("kind") == "panic":
                self.panic_note = ""
        telemetry = feed.telemetry
        self.draw_statusbar(telemetry, feed.last_wall)
        if feed.version == self._drawn_version:
            return
        self._drawn_version = feed.version
        self.redraws += 1
        self.telemetry = telemetry
        self.panel["pose"].update(panels.pose_panel(telemetry, feed.waydisc_m))
        pose = panels.pose_of(telemetry)
        lines, frame = render_track(
            feed.track,
            pose,
            panels.goal_of(telemetry),
            feed.waydisc_m,
            PLOT_WIDTH,
            PLOT_HEIGHT,
            anchor=panels.point_of(panels.pick(telemetry.get("umbilical"), "anchor", "anchor_m")),
        )
        plot = self.panel["plot"]
        plot.update(escape("\n".join(lines)))
        plot.border_subtitle = f"1 row = {frame.m_per_row:.2f} m  X goal  o waydisc  . track"
        self.panel["actuators"].update(panels.actuator_panel(telemetry))
        self.panel["active"].update(panels.active_panel(telemetry))
        progress = panels.progress_of(telemetry)
        self.progress_bar.update(progress=0.0 if progress is None else 100.0 * progress)
        self.panel["mode"].update(panels.mode_panel(telemetry))
        umbilical = self.panel["umbilical"]
        umbilical.update(panels.umbilical_panel(telemetry))
        state, _fraction = panels.umbilical_state(telemetry)
        umbilical.set_class(state == "warn", "warn")
        umbilical.set_class(state == "critical", "critical")
        self.panel["wear"].update(panels.wear_panel(telemetry))

    def draw_statusbar(self, telemetry: Mapping[str, Any], last_wall: float) -> None:
        bar = self.statusbar
        latched = panels.estop_latched(telemetry)
        parts = [
            f"gateway {escape(self.endpoint)}",
            f"client {escape(self.link.client_id)}",
            f"authority {escape(self.authority)}",
        ]
        if self.feed.received == 0:
            parts.append("[yellow]waiting for telemetry[/]")
        elif time.monotonic() - last_wall > STALE_TELEMETRY_S:
            parts.append(f"[b red]NO TELEMETRY for {time.monotonic() - last_wall:.0f} s[/]")
        if latched:
            parts.append("[b reverse red] PANIC LATCHED [/]")
        elif self.panic_note:
            parts.append(f"[b red]{escape(self.panic_note)}[/]")
        bar.update("  |  ".join(parts))
        bar.set_class(latched, "latched")

    # ---- the command line -----------------------------------------------------------

    @on(Input.Changed, "#cmdline")
    def show_help(self, event: Input.Changed) -> None:
        self.home.query_one("#cmdhelp", Static).update(describe_line(event.value, self.commands))

    @on(Input.Submitted, "#cmdline")
    def submit_command(self, event: Input.Submitted) -> None:
        line = event.value.strip()
        if not line:
            return
        try:
            name, args = parse_command_line(line, self.commands)
        except CommandLineError as exc:
            self.show_reply(f"[b red]not sent[/] (console): {escape(str(exc))}")
            return
        event.input.value = ""
        self.show_reply(f"sending {escape(line)} ...", log=False)
        self.send_command(name, args, line)

    @work(thread=True, group="queries")
    def send_command(self, name: str, args: dict[str, Any], line: str) -> None:
        try:
            reply = self.link.command(name, args)
        except Exception as exc:  # a dead gateway must show on screen, not kill the console
            self.call_from_thread(
                self.show_reply, f"[b red]no answer[/] to {escape(line)}: {escape(str(exc))}"
            )
            return
        self.call_from_thread(self.show_answer, name, line, reply)

    def show_answer(self, name: str, line: str, reply: Any) -> None:
        """The gateway's answer to `line` on the reply line; in the event log only if no event says it."""
        if reply.status == "accepted":
            text = f"[b green]accepted[/] #{reply.command_id} {escape(line)}"
        else:
            text = f"[b red]{escape(reply.status or 'rejected')}[/] {escape(line)}: {escape(reply.reason)}"
        self.show_reply(text, log=self.echo.log_answer(reply.status, name, reply.reason or ""))

    def show_reply(self, text: str, log: bool = True) -> None:
        """The answer line under the command line; `log` also writes it to the event log."""
        self.last_reply = text
        self.reply_line.update(text)
        if log:
            self.event_log.write(f"[dim]console[/]  {text}")

    # ---- actions --------------------------------------------------------------------

    def action_panic(self) -> None:
        """F1: latch the panic stop. No confirmation, from any screen, whatever is focused."""
        self.panic_note = "PANIC SENT"
        self.draw_statusbar(self.telemetry, time.monotonic())
        self.send_panic()

    def panic_now(self, why: str = "") -> dict[str, Any]:
        """The panic query F1 sends (blocking: off the UI thread), `why` added to its source."""
        source = f"console:{self.link.client_id}" + (f" ({why})" if why else "")
        return self.link.panic(source)

    @work(thread=True, group="panic")
    def send_panic(self) -> None:
        try:
            answer = self.panic_now()
        except Exception as exc:
            self.call_from_thread(
                self.show_reply, f"[b reverse red] PANIC NOT ANSWERED [/] {escape(str(exc))}"
            )
            return
        status = escape(str(answer.get("status", "?")))
        time_s = panels.fmt(answer.get("time_s"))
        self.call_from_thread(self.show_reply, f"[b reverse red] PANIC {status} [/] at t {time_s} s")

    def action_take_authority(self) -> None:
        self.authority_query("take")

    def action_release_authority(self) -> None:
        self.authority_query("release")

    @work(thread=True, group="queries")
    def authority_query(self, action: str) -> None:
        try:
            reply = self.link.take_authority() if action == "take" else self.link.release_authority()
        except Exception as exc:
            self.call_from_thread(
                self.show_reply, f"[b red]authority {action}: no answer[/] {escape(str(exc))}"
            )
            return
        self.call_from_thread(self.authority_answered, action, reply.status, reply.holder, reply.reason)

    def authority_answered(self, action: str, status: str, holder: str | None, reason: str) -> None:
        if status in ("granted", "ok"):
            self.authority = "HELD"
        elif status == "released":
            self.authority = "not held"
        elif holder:
            self.authority = f"held by {holder}"
        colour = "green" if status in ("granted", "released", "ok") else "red"
        text = f"authority {action}: [b {colour}]{escape(status)}[/]"
        if holder:
            text += f" (holder {escape(holder)})"
        if reason:
            text += f" {escape(reason)}"
        self.show_reply(text)
        self.draw_statusbar(self.telemetry, time.monotonic())

    def action_reset(self) -> None:
        """F5: reset, after a confirmation (it re-arms a rover the buddies stopped)."""

        def confirmed(answer: bool | None) -> None:
            if answer:
                self.send_reset()
            else:
                self.show_reply("reset cancelled")

        if isinstance(self.screen, Confirm):
            return
        self.push_screen(ConfirmReset(), confirmed)

    @work(thread=True, group="queries")
    def send_reset(self) -> None:
        try:
            answer = self.link.reset()
        except Exception as exc:
            self.call_from_thread(self.show_reply, f"[b red]reset: no answer[/] {escape(str(exc))}")
            return
        status = str(answer.get("status", "?"))
        colour = "green" if status == "reset" else "red"
        reason = answer.get("reason")
        text = f"reset: [b {colour}]{escape(status)}[/]" + (f" {escape(str(reason))}" if reason else "")
        self.call_from_thread(self.show_reply, text)

    def action_quit(self) -> None:
        """Ctrl+Q: quit. While a job runs it asks first, and yes stops the job (the panic stop for a
        procedure, the stacks for a campaign) before the app exits, so nothing goes on commanding a rover
        once the screen, and F1 with it, is gone."""
        if self.quitting:
            return
        job = self.jobs.active_job()
        if job is None:
            self.quitting = True
            self.exit()
            return
        if isinstance(self.screen, ConfirmQuit):
            return

        def confirmed(answer: bool | None) -> None:
            if answer:
                self.quit_stopping_job(job)
            else:
                self.show_reply("quit cancelled")

        self.push_screen(ConfirmQuit(job), confirmed)

    def quit_stopping_job(self, job: str) -> None:
        self.quitting = True
        self.show_reply(f"[b red]quitting[/]: stopping the {escape(job)} first ...")
        self.stop_job_and_exit()

    @work(thread=True, group="quit")
    def stop_job_and_exit(self) -> None:
        """Stop the job, wait a bounded time for its thread, exit. The UI (and F1) stays up meanwhile."""
        self.jobs.stop_and_wait("the operator quit the console")
        self.call_from_thread(self.exit)

    @property
    def quit_notes(self) -> list[str]:
        """What quitting did to a running job (the panic's answer, stacks stopped), for `vstb console` to
        print once the screen is gone."""
        jobs = getattr(self, "jobs", None)
        return list(jobs.stop_notes) if jobs is not None else []

    def job_left_running(self) -> bool:
        """A job stopped on quit whose thread had not ended when the app returned."""
        jobs = getattr(self, "jobs", None)
        return jobs is not None and jobs.job_left_running()

    def action_show_tab(self, tab: str) -> None:
        """F6/F7: switch tabs. Focus moves first, to the command line (outside the tabs), because a
        TabbedContent switches back to whichever pane holds the focused widget."""
        self.cmdline.focus()
        self.home.query_one("#tabs", TabbedContent).active = tab

    def action_clear_track(self) -> None:
        self.feed.clear_track()
        self._drawn_version = -1

    @work(thread=True, group="queries")
    def fetch_status(self) -> None:
        """Fill the panels from `vstb/status` before the first tick arrives."""
        try:
            telemetry = self.link.status()
        except Exception as exc:
            self.call_from_thread(self.show_reply, f"[yellow]status: no answer yet[/] {escape(str(exc))}")
            return
        if telemetry and self.feed.received == 0:
            self.feed.push_telemetry(telemetry)
