"""The wear study of the paper's section 3 (Tables 1 and 2, Figures 5 and 6), run on the emulator.

Two canonical cases, each method on a fresh stack so its MCAP holds that method alone:

(a) precision approach: a GO_TO ended with the rover 20 cm to the side of the line to the target,
    3 m short of it. Traditional: TURN_TO the goal (deadband 2 deg, so it turns in place), then
    straight ARC_UNTILs to the goal line. Arcs: ARC_UNTIL_TO along a gentle arc until pointing at the
    goal, then ARC_TO onto it.
(b) dogleg around an obstacle: from the origin heading north to (8, 8) heading east. Single turn:
    8 m, TURN 90 deg, 8 m. Double turn: 6 m, TURN 45, 2.83 m, TURN 45, 6 m. Arcs: 3 m, ARC_TO the
    goal at (8, 5) (a quarter circle of radius 5 m), 3 m.

Wheel and steer rotation come from the encoder frames in each MCAP through `logs.review` (the
same numbers `vstb review` prints), never from the commands. Beside the measured steer stand the
geometric minimum of the method's commands (`firmware_model.wear`: ideal execution, corners out to
each command's angles and on to the next one's) and the model's own count of its steer commands. The
paper's RSVP figures are shown beside ours; the paths are ours, so absolute degrees differ and the
percentages are what compare. Each terrain (flat, sand, slope:DEG, marsyard) runs every method.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_model.commands import parse_command
from firmware_model.wear import sequence_steer_minimum_deg
from gateway.stack import Stack
from logs.paths import check_out_dir
from logs.review import read_log, summarize, wheel_tracks
from procedures.api import Conductor
from procedures.errors import ProcedureArgumentError, ProcedureError
from procedures.frames import RoverPoint, rover_to_site
from procedures.interrupt import Interrupted, as_interrupted, stop_stacks
from procedures.session import GATEWAY_ARGS, client_options
from vstb_sim.errors import SimInputError
from vstb_sim.terrain import make_terrain
from wire.zenoh_auth import AuthFile

STEER_LIMIT_NOTE = (
    "steer = sum over the 4 corner actuators, wheel = sum over the 6 wheels (degrees, from the encoders); "
    "steer min = the geometric minimum of the commands (ideal execution); commanded = the model's count "
    "of its steer commands"
)
DEFAULT_TERRAINS: tuple[str, ...] = ("flat",)


@dataclass(frozen=True)
class Step:
    """One command of a method, with the sim-time budget for it to end."""

    command: str
    args: dict[str, Any]
    timeout_sim_s: float = 600.0


@dataclass(frozen=True)
class Method:
    """One way of doing a case: a goal (rover frame at the start, m) and the command sequence."""

    case: str
    method: str
    label: str
    goal_rover_m: RoverPoint | None
    steps: tuple[Step, ...]

    def steer_minimum_deg(self) -> float:
        """The least steer (deg) its commands need, executed ideally from the start (origin, heading 0,
        corners straight; the goal is in the start's rover frame, which is then the site frame)."""
        goal = None if self.goal_rover_m is None else (self.goal_rover_m.x, self.goal_rover_m.y)
        return sequence_steer_minimum_deg([parse_command(s.command, s.args) for s in self.steps], goal=goal)


APPROACH_GOAL_M = RoverPoint(3.0, 0.2)
"""Target 3 m ahead and 20 cm to the right of where the GO_TO left the rover."""
DOGLEG_ARC_GOAL_M = RoverPoint(8.0, 5.0)
"""Where the dogleg's quarter circle ends: 8 m ahead and 5 m right of the start (north and east)."""

METHODS: tuple[Method, ...] = (
    Method(
        "precision_approach",
        "traditional",
        "(a) Traditional: TURN_TO, then ARC_UNTILs",
        APPROACH_GOAL_M,
        (
            Step("TURN_TO", {"deadband_rad": math.radians(2.0)}),
            Step(
                "ARC_UNTIL",
                {"arc_length_m": 2.0, "delta_heading_rad": 0.0, "waydisc_m": 0.0, "goal_line": True},
            ),
            Step(
                "ARC_UNTIL",
                {"arc_length_m": 2.0, "delta_heading_rad": 0.0, "waydisc_m": 0.0, "goal_line": True},
            ),
        ),
    ),
    Method(
        "precision_approach",
        "arcs",
        "(b) New: ARC_UNTIL_TO, then ARC_TO",
        APPROACH_GOAL_M,
        (
            Step(
                "ARC_UNTIL_TO",
                {"arc_length_m": 2.0, "delta_heading_rad": 0.15, "deadband_rad": math.radians(0.5)},
            ),
            Step("ARC_TO", {"arc_length_m": 4.0, "waydisc_m": 0.0}),
        ),
    ),
    Method(
        "dogleg",
        "single_turn",
        "(a) Single 90 deg turn",
        None,
        (
            Step("ARC", {"arc_length_m": 8.0, "delta_heading_rad": 0.0}),
            Step("TURN", {"delta_heading_rad": math.pi / 2}),
            Step("ARC", {"arc_length_m": 8.0, "delta_heading_rad": 0.0}),
        ),
    ),
    Method(
        "dogleg",
        "double_turn",
        "(b) Two 45 deg turns",
        None,
        (
            Step("ARC", {"arc_length_m": 6.0, "delta_heading_rad": 0.0}),
            Step("TURN", {"delta_heading_rad": math.pi / 4}),
            Step("ARC", {"arc_length_m": 2.0 * math.sqrt(2.0), "delta_heading_rad": 0.0}),
            Step("TURN", {"delta_heading_rad": math.pi / 4}),
            Step("ARC", {"arc_length_m": 6.0, "delta_heading_rad": 0.0}),
        ),
    ),
    Method(
        "dogleg",
        "arcs",
        "(c) Arcing: 3 m, ARC_TO, 3 m",
        DOGLEG_ARC_GOAL_M,
        (
            Step("ARC", {"arc_length_m": 3.0, "delta_heading_rad": 0.0}),
            Step("ARC_TO", {"arc_length_m": 9.0, "waydisc_m": 0.0}),
            Step("ARC", {"arc_length_m": 3.0, "delta_heading_rad": 0.0}),
        ),
    ),
)

PAPER: dict[tuple[str, str], tuple[float, float]] = {
    ("precision_approach", "traditional"): (5077.2, 373.8),
    ("precision_approach", "arcs"): (4833.3, 33.1),
    ("dogleg", "single_turn"): (30566.3, 373.8),
    ("dogleg", "double_turn"): (26608.1, 474.6),
    ("dogleg", "arcs"): (24582.7, 111.5),
}
"""(wheel deg, steer deg) of the paper's Tables 1 and 2 (RSVP simulation)."""

PAPER_PCT: dict[tuple[str, str, str], tuple[float, float]] = {
    ("precision_approach", "traditional", "arcs"): (-4.8, -91.2),
    ("dogleg", "single_turn", "arcs"): (-19.6, -70.6),
    ("dogleg", "double_turn", "arcs"): (-7.6, -85.2),
}
"""(wheel %, steer %) as printed in Tables 1 and 2 (they differ slightly from the tables' own degrees)."""

COMPARISONS: tuple[tuple[str, str, str], ...] = (
    ("precision_approach", "traditional", "arcs"),
    ("dogleg", "single_turn", "arcs"),
    ("dogleg", "double_turn", "arcs"),
)
"""(case, from, to) pairs whose % difference the paper reports."""


@dataclass
class MethodResult:
    """One method's measured wheel and steer rotation on one terrain and where its log and plot are."""

    method: Method
    terrain: str
    wheel_deg: float
    steer_deg: float
    """Counted from the encoders through the backlash (logs.review)."""
    steer_raw_deg: float
    """Sum of |change| of the steer readings, encoder dither included."""
    steer_cmd_deg: float | None
    """The model's count of its steer commands (telemetry wear.steer_cmd_deg), None if not logged."""
    steer_min_deg: float
    """The geometric minimum of the method's commands."""
    distance_m: float
    sim_s: float
    wall_s: float
    log: str
    endings: list[dict[str, Any]]
    tracks: list[tuple[float, float, float]] = field(default_factory=list)
    """Truth poses (x, y, heading) from the log, for the wheel-track plots."""

    @property
    def steer_ratio(self) -> float | None:
        """Measured steer over the geometric minimum (None when the minimum is 0)."""
        return self.steer_deg / self.steer_min_deg if self.steer_min_deg > 0.0 else None

    @property
    def command_agreement(self) -> float | None:
        """The model's commanded steer over the encoder count (None when either is missing or 0)."""
        if self.steer_cmd_deg is None or self.steer_deg <= 0.0:
            return None
        return self.steer_cmd_deg / self.steer_deg

    def as_dict(self) -> dict[str, Any]:
        paper_wheel, paper_steer = PAPER[(self.method.case, self.method.method)]
        ratio, agreement = self.steer_ratio, self.command_agreement
        return {
            "terrain": self.terrain,
            "case": self.method.case,
            "method": self.method.method,
            "label": self.method.label,
            "wheel_deg": round(self.wheel_deg, 1),
            "steer_deg": round(self.steer_deg, 1),
            "steer_raw_deg": round(self.steer_raw_deg, 1),
            "steer_cmd_deg": None if self.steer_cmd_deg is None else round(self.steer_cmd_deg, 1),
            "steer_min_deg": round(self.steer_min_deg, 1),
            "steer_over_min": None if ratio is None else round(ratio, 3),
            "steer_cmd_over_measured": None if agreement is None else round(agreement, 4),
            "distance_m": round(self.distance_m, 3),
            "paper_wheel_deg": paper_wheel,
            "paper_steer_deg": paper_steer,
            "sim_s": round(self.sim_s, 1),
            "wall_s": round(self.wall_s, 1),
            "log": self.log,
            "commands": [{"command": s.command, "args": s.args} for s in self.method.steps],
            "endings": self.endings,
        }


def percent(before: float, after: float) -> float:
    """Percent change from `before` to `after` (negative: less)."""
    return 100.0 * (after - before) / before if before else math.nan


class WearStudyError(ProcedureError, RuntimeError):
    """A method could not be run to its end; the message names the method, the step and the log."""


def terrain_slug(terrain: str) -> str:
    """A terrain name as a file-name part ("slope:10" -> "slope-10")."""
    return terrain.replace(":", "-")


def run_method(method: Method, out_dir: Path, plant: str, seed: int, terrain: str,
               auth: str | None = None) -> MethodResult:
    """Run one method on a fresh stack and measure it from its MCAP (`auth`: as run_wear_study's)."""
    wall_start = time.monotonic()
    name = f"{method.case}-{method.method}"
    slug = terrain_slug(terrain)
    stack = Stack(
        plant=plant,
        terrain=terrain,
        seed=seed,
        run_dir=out_dir / "runs" / slug / name,
        log_dir=out_dir / "logs" / slug / name,
        gateway_args=GATEWAY_ARGS,
        auth=auth,
    )
    endings: list[dict[str, Any]] = []
    with stack:
        log_path = str(stack.log_path)
        options = client_options(stack)  # signed in as the auth file's first conductor, if any
        client_id = options["credential"].user if "credential" in options else f"wear-{name}"
        with Conductor.connect(stack.zenoh_port, client_id=client_id, log_path=log_path, **options) as tc:
            if method.goal_rover_m is not None:
                goal = rover_to_site(method.goal_rover_m, tc.estimate())
                reply = tc.send_and_assert("NAV_GOAL", {"x_m": goal.x, "y_m": goal.y})
                assert reply.command_id is not None
                tc.await_completion(reply.command_id, timeout_sim_s=30.0)
            for step in method.steps:
                reply = tc.send_and_assert(step.command, step.args)
                assert reply.command_id is not None
                event = tc.await_completion(reply.command_id, timeout_sim_s=step.timeout_sim_s, expect=None)
                endings.append(
                    {"command": step.command, "kind": event.get("kind"), "reason": event.get("reason")}
                )
                if event.get("kind") != "completed":
                    raise WearStudyError(
                        f"wear study {name} on {terrain}: step {step.command} {step.args}: expected "
                        f"completed; seen {event.get('kind')} ({event.get('reason')}); log: {log_path}"
                    )
            tc.await_stopped(timeout_sim_s=30.0)
            sim_s = tc.sim_time_s or 0.0
    data = read_log(log_path)  # after the stack stopped: the MCAP is closed with its summary
    review = summarize(data)
    wear = (data.telemetry_last or {}).get("wear") or {}
    commanded = wear.get("steer_cmd_deg")
    return MethodResult(
        method=method,
        terrain=terrain,
        wheel_deg=float(review["wheel_deg"]),
        steer_deg=float(review["steer_deg"]),
        steer_raw_deg=float(review["steer_raw_deg"]),
        steer_cmd_deg=float(commanded) if isinstance(commanded, int | float) else None,
        steer_min_deg=method.steer_minimum_deg(),
        distance_m=float(review.get("distance_m") or 0.0),
        sim_s=sim_s,
        wall_s=time.monotonic() - wall_start,
        log=log_path,
        endings=endings,
        tracks=[(p.x_m, p.y_m, p.heading_rad) for p in (data.truth or data.estimate)],
    )


@dataclass
class WearStudyResult:
    """All methods' results on every terrain, the comparisons and the files written."""

    plant: str
    results: list[MethodResult]
    terrains: tuple[str, ...] = DEFAULT_TERRAINS
    files: dict[str, str] = field(default_factory=dict)
    wall_s: float = 0.0

    def get(self, case: str, method: str, terrain: str | None = None) -> MethodResult:
        terrain = self.terrains[0] if terrain is None else terrain
        return next(r for r in self.results
                    if r.method.case == case and r.method.method == method and r.terrain == terrain)

    def comparisons(self, terrain: str | None = None) -> list[dict[str, Any]]:
        """The paper's % differences, ours beside them, on one terrain (all when None)."""
        rows = []
        for name in self.terrains if terrain is None else (terrain,):
            for case, before, after in COMPARISONS:
                a, b = self.get(case, before, name), self.get(case, after, name)
                paper_wheel_pct, paper_steer_pct = PAPER_PCT[(case, before, after)]
                rows.append(
                    {
                        "terrain": name,
                        "case": case,
                        "from": before,
                        "to": after,
                        "wheel_pct": round(percent(a.wheel_deg, b.wheel_deg), 1),
                        "steer_pct": round(percent(a.steer_deg, b.steer_deg), 1),
                        "paper_wheel_pct": paper_wheel_pct,
                        "paper_steer_pct": paper_steer_pct,
                    }
                )
        return rows

    def as_dict(self) -> dict[str, Any]:
        return {
            "plant": self.plant,
            "terrains": list(self.terrains),
            "note": STEER_LIMIT_NOTE,
            "wall_s": round(self.wall_s, 1),
            "cases": [r.as_dict() for r in self.results],
            "comparisons": self.comparisons(),
        }


CASE_TITLES = {"precision_approach": "Table 1: precision approach", "dogleg": "Table 2: dogleg"}
COMPARISON_LABELS = {
    ("precision_approach", "traditional", "arcs"): "precision approach: traditional → arcs (Table 1)",
    ("dogleg", "single_turn", "arcs"): "dogleg: single 90° turn → arcs (Table 2)",
    ("dogleg", "double_turn", "arcs"): "dogleg: two 45° turns → arcs (Table 2)",
}


def _num(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def wear_table(study: WearStudyResult) -> str:
    """One table per terrain: Tables 1 and 2 with ours beside the paper's, the measured steer beside its
    geometric minimum and the model's commanded count, then the % differences (Markdown)."""
    lines: list[str] = []
    for terrain in study.terrains:
        lines += [
            f"### Terrain {terrain} ({study.plant} plant): Tables 1 and 2",
            "",
            "| case | method | wheel [deg] | steer [deg] | steer min [deg] | steer / min | commanded "
            "steer [deg] | paper wheel [deg] | paper steer [deg] |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in study.results:
            if r.terrain != terrain:
                continue
            pw, ps = PAPER[(r.method.case, r.method.method)]
            lines.append(
                f"| {CASE_TITLES[r.method.case]} | {r.method.label} | {r.wheel_deg:.1f} | "
                f"{r.steer_deg:.1f} | {r.steer_min_deg:.1f} | {_num(r.steer_ratio, '.3f')} | "
                f"{_num(r.steer_cmd_deg, '.1f')} | {pw:.1f} | {ps:.1f} |"
            )
        for row in study.comparisons(terrain):
            label = COMPARISON_LABELS[(row["case"], row["from"], row["to"])]
            lines.append(
                f"| {label} | % difference | {row['wheel_pct']:+.1f}% | {row['steer_pct']:+.1f}% | | | | "
                f"{row['paper_wheel_pct']:+.1f}% | {row['paper_steer_pct']:+.1f}% |"
            )
        lines.append("")
    return "\n".join(lines)


def percent_table(study: WearStudyResult) -> str:
    """The % differences per terrain beside the paper's, one row per comparison (Markdown, for README)."""
    terrains = " | ".join(f"{t}: wheel / steer" for t in study.terrains)
    head = f"| case | {terrains} | paper: wheel / steer |"
    lines = [head, "|---|" + "---:|" * (len(study.terrains) + 1)]
    for key in COMPARISONS:
        cells = []
        for terrain in study.terrains:
            row = next(c for c in study.comparisons(terrain) if (c["case"], c["from"], c["to"]) == key)
            cells.append(f"{row['wheel_pct']:+.1f} % / {row['steer_pct']:+.1f} %")
        paper_wheel, paper_steer = PAPER_PCT[key]
        lines.append(f"| {COMPARISON_LABELS[key]} | " + " | ".join(cells)
                     + f" | {paper_wheel:+.1f} % / {paper_steer:+.1f} % |")
    return "\n".join(lines) + "\n"


def plot_tracks(study: WearStudyResult, out_dir: Path) -> list[Path]:
    """One PNG per terrain and case, a panel per method, wheel tracks seen from above as in Figures 5
    and 6 (tracks_<case>_<terrain>.png)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from logs.review import PoseSample

    written = []
    for terrain in study.terrains:
        for case, title in (
            ("precision_approach", "Figure 5: precision approach"),
            ("dogleg", "Figure 6: dogleg"),
        ):
            results = [r for r in study.results if r.method.case == case and r.terrain == terrain]
            fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 5.5), squeeze=False)
            for ax, r in zip(axes[0], results, strict=True):
                poses = [PoseSample(0.0, x, y, h) for x, y, h in r.tracks]
                for wheel, pts in wheel_tracks(poses).items():
                    steered = wheel[1] in "FR"
                    ax.plot(
                        [p[1] for p in pts],
                        [p[0] for p in pts],
                        lw=1.0,
                        color="tab:orange" if steered else "tab:blue",
                    )
                ax.plot([p.y_m for p in poses], [p.x_m for p in poses], "k--", lw=0.7)
                ax.set_title(
                    f"{r.method.label}\nwheel {r.wheel_deg:.0f} deg, steer {r.steer_deg:.1f} deg "
                    f"(min {r.steer_min_deg:.1f})",
                    fontsize=9,
                )
                ax.set_xlabel("y east (m)")
                ax.set_ylabel("x north (m)")
                ax.set_aspect("equal", adjustable="datalim")
                ax.grid(True, lw=0.3)
            fig.suptitle(f"{title} on {terrain}: wheel tracks (orange: steered corners, blue: middle wheels)")
            fig.tight_layout()
            path = out_dir / f"tracks_{case}_{terrain_slug(terrain)}.png"
            fig.savefig(path, dpi=100)
            plt.close(fig)
            written.append(path)
    return written


def run_wear_study(
    out_dir: str | Path = "out/wear",
    plant: str = "physics",
    seed: int = 0,
    terrains: tuple[str, ...] | list[str] = DEFAULT_TERRAINS,
    progress: Callable[[str], None] | None = None,
    jobs: int = 1,
    auth: str | None = None,
) -> WearStudyResult:
    """Run every method on every terrain (`jobs` at a time, each on its own stack), write wear.json,
    wear.md and the track PNGs into out_dir; return the result. `auth` (an --auth file,
    wire.zenoh_auth) makes every stack's router require sign-in, as for run_campaign; a bad file is
    an AuthFileError, an out_dir that is a file or a terrain the emulator would refuse a
    ProcedureArgumentError, before any stack starts."""
    out = check_out_dir(out_dir, "--out", ProcedureArgumentError)
    terrains = tuple(terrains)
    if not terrains:
        raise ProcedureArgumentError("--terrain: no terrain given")
    for terrain in terrains:
        try:
            make_terrain(terrain)  # the emulator's own check: its names and the slope's range
        except SimInputError as exc:
            raise ProcedureArgumentError(f"--terrain {terrain}: {exc}") from None
    if auth is not None:
        AuthFile.load(auth)
    out.mkdir(parents=True, exist_ok=True)
    wall_start = time.monotonic()

    def one(job: tuple[str, Method]) -> MethodResult:
        terrain, method = job
        if progress is not None:
            progress(f"wear study: {terrain} / {method.case} / {method.method}")
        return run_method(method, out, plant, seed, terrain, auth=auth)

    jobs_list = [(terrain, method) for terrain in terrains for method in METHODS]
    pool = ThreadPoolExecutor(max_workers=max(1, jobs))
    futures = [pool.submit(one, job) for job in jobs_list]
    try:
        results = [future.result() for future in futures]
    except (Interrupted, KeyboardInterrupt) as exc:
        interrupted = as_interrupted(exc)
        done = [f.result() for f in futures if f.done() and not f.cancelled() and f.exception() is None]
        pool.shutdown(wait=False, cancel_futures=True)
        stop_stacks(interrupted)
        interrupted.report = _write_partial(out, plant, terrains, jobs_list, done, interrupted.signal_name,
                                            time.monotonic() - wall_start)
        raise interrupted from None
    pool.shutdown()
    study = WearStudyResult(plant=plant, results=results, terrains=terrains,
                            wall_s=time.monotonic() - wall_start)
    (out / "wear.json").write_text(json.dumps(study.as_dict(), indent=1) + "\n")
    (out / "wear.md").write_text(
        f"# Wear study\n\n{STEER_LIMIT_NOTE}.\n\n{wear_table(study)}\n"
        f"### Percent differences per terrain\n\n{percent_table(study)}"
    )
    study.files = {"json": str(out / "wear.json"), "markdown": str(out / "wear.md")}
    for path in plot_tracks(study, out):
        study.files[path.stem] = str(path)
    return study


def _write_partial(
    out: Path, plant: str, terrains: tuple[str, ...], jobs: list[tuple[str, Method]],
    done: list[MethodResult], signal_name: str, wall_s: float,
) -> str:
    """wear.json of an interrupted study: the methods that ran, those that did not, and the signal
    (no comparisons: they need every method of a case); its path."""
    ran = {(r.terrain, r.method.case, r.method.method) for r in done}
    partial = {
        "plant": plant,
        "terrains": list(terrains),
        "interrupted": signal_name,
        "note": STEER_LIMIT_NOTE,
        "wall_s": round(wall_s, 1),
        "cases": [r.as_dict() for r in done],
        "not_run": [f"{t}/{m.case}/{m.method}" for t, m in jobs if (t, m.case, m.method) not in ran],
    }
    path = out / "wear.json"
    path.write_text(json.dumps(partial, indent=1) + "\n")
    return str(path)
