"""The Monte Carlo reports: montecarlo.json, montecarlo.md, junit.xml and the plots.

    paths = write_reports(report, out_dir)      # report from build_report(records, ...)

Rates come with 95 % Wilson intervals; a scenario meets its required rate only if the interval's LOWER
bound reaches it. Every failed run is listed with the exact command that replays it alone.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

from procedures.montecarlo.runs import REGIONS
from procedures.montecarlo.stats import group
from procedures.report import junit_classname


def build_report(
    records: list[dict[str, Any]],
    *,
    retried: int,
    wall_s: float,
    required: dict[str, float | None],
    meta: dict[str, Any],
) -> dict[str, Any]:
    """The montecarlo.json object: summary, by_scenario (with required rates), by_terrain, by_region, runs."""
    passed = sum(1 for r in records if r["passed"])
    inconclusive = sum(1 for r in records if r.get("inconclusive"))
    return {
        "summary": {
            "runs": len(records),
            "passed": passed,
            "failed": len(records) - passed - inconclusive,
            "inconclusive": inconclusive,
            "retried": retried,
            "testbed_reruns": sum(int(r.get("testbed_reruns") or 0) for r in records),
            "stacks_started": sum(int(r.get("stacks_started") or 0) for r in records),
            "wall_s": wall_s,
            "sim_s": sum(float(r.get("sim_s") or 0.0) for r in records),
            **({"interrupted": meta["interrupted"]} if meta.get("interrupted") else {}),
        },
        "meta": meta,
        "by_scenario": group(records, lambda r: r["scenario_id"], lambda key: required.get(key)),
        "by_terrain": group(records, lambda r: r["terrain"]),
        "by_region": group(records, lambda r: r.get("region") or "unknown"),
        "runs": records,
    }


def short(report: dict[str, Any]) -> bool:
    """True when any scenario with a required rate falls short of it (lower bound below)."""
    return any(row["meets"] is False for row in report["by_scenario"])


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f} %"


def _table(rows: list[dict[str, Any]], title: str, with_required: bool) -> list[str]:
    head = f"| {title} | runs | passed | rate | 95 % interval |"
    rule = "|---|---:|---:|---:|---|"
    if with_required:
        head += " required | meets |"
        rule += "---:|---|"
    lines = [head, rule]
    for row in rows:
        lo, hi = row["ci95"]
        line = (f"| {row['id']} | {row['runs']} | {row['passed']} | {_pct(row['rate'])} "
                f"| {_pct(lo)} - {_pct(hi)} |")
        if with_required:
            meets = "-" if row["meets"] is None else ("yes" if row["meets"] else "**NO**")
            line += f" {_pct(row['required_rate'])} | {meets} |"
        lines.append(line)
    return lines


def to_markdown(report: dict[str, Any]) -> str:
    s, meta = report["summary"], report["meta"]
    lines = [
        f"# Monte Carlo: {meta.get('dispersions_name', '')} dispersions, {meta.get('plant')} plant",
        "",
        f"{s['runs']} runs, {s['passed']} passed, {s['failed']} failed, {s['inconclusive']} inconclusive "
        f"(the testbed failed twice, not the rover: left out of the rates), {s['retried']} retried "
        f"(a worker died while running them), {s['testbed_reruns']} rerun after a testbed failure "
        f"(a starved machine or a stack that died), {s.get('stacks_started', 0)} stacks started "
        f"(workers keep theirs between runs); wall {s['wall_s']:.1f} s, sim {s['sim_s']:.1f} s; "
        f"seed {meta.get('seed')}, cluster {meta.get('cluster')} ({meta.get('workers')} workers).",
        "",
        *([f"**Interrupted by {s['interrupted']}**: {s['runs']} of {meta.get('planned_runs')} runs came back "
           "before it; the rest were cancelled.", ""] if s.get("interrupted") else []),
        "A scenario meets its required rate only if the lower bound of its 95 % Wilson interval does.",
        "",
        "## By scenario",
        "",
        *_table(report["by_scenario"], "scenario", True),
        "",
        "## By terrain",
        "",
        *_table(report["by_terrain"], "terrain", False),
        "",
        "## By goal region (Figure 12)",
        "",
        *_table(report["by_region"], "region", False),
        "",
        "## Failed runs",
        "",
    ]
    failed = [r for r in report["runs"] if not r["passed"] and not r.get("inconclusive")]
    inconclusive = [r for r in report["runs"] if r.get("inconclusive")]
    for title, runs in (("", failed), ("## Inconclusive runs (the testbed failed)", inconclusive)):
        if title:
            lines += ["", title, ""]
        if not runs:
            lines.append("None.")
        for r in runs:
            lines += [
                f"- run {r['run_id']} `{r['test_id']}` on {r['draw'].get('terrain')}: {r['reason']}",
                f"  replay: `{r.get('replay', '')}`",
            ]
    return "\n".join(lines) + "\n"


def to_junit(report: dict[str, Any]) -> str:
    s = report["summary"]
    suite = ET.Element(
        "testsuite", name="montecarlo", tests=str(s["runs"]), failures=str(s["failed"]),
        errors=str(s["inconclusive"]), time=f"{s['wall_s']:.3f}",
    )
    for r in report["runs"]:
        case = ET.SubElement(
            suite, "testcase", classname=junit_classname(r["scenario_id"], "Monte Carlo"),
            name=f"run-{r['run_id']} {r['test_id']} [{r['draw'].get('terrain')}]",
            time=f"{float(r.get('wall_s') or 0.0):.3f}",
        )
        if not r["passed"]:
            kind = "error" if r.get("inconclusive") else "failure"  # junit: error = could not be judged
            failure = ET.SubElement(case, kind, message=str(r["reason"])[:500])
            failure.text = f"{r['reason']}\nreplay: {r.get('replay', '')}"
    return ET.tostring(suite, encoding="unicode")


# ---- plots ----------------------------------------------------------------------------------------

REGION_ANGLE_RAD = {name: i * math.pi / 4 for i, name in enumerate(REGIONS)}


def plot_region_map(report: dict[str, Any], path: Path) -> None:
    """Pass rate by goal region as a polar map like Figure 12 (forward up, right to the right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(6.5, 6.5))
    ax = fig.add_subplot(projection="polar")
    ax.set_theta_zero_location("N")
    ax.set_theta_direction(-1)  # +y (right) is clockwise from forward, as seen from above
    cmap = plt.get_cmap("RdYlGn")
    for row in report["by_region"]:
        if row["rate"] is None:
            continue
        color = cmap(row["rate"])
        label = f"{row['id']}\n{100 * row['rate']:.0f} % of {row['runs']}"
        if row["id"] in REGION_ANGLE_RAD:
            theta = REGION_ANGLE_RAD[row["id"]]
            ax.bar(theta, 3.0, width=math.pi / 4 * 0.95, bottom=1.2, color=color, edgecolor="k", alpha=0.85)
            ax.text(theta, 3.2, label, ha="center", va="center", fontsize=8)
        elif row["id"] == "near_origin":
            ax.bar(0.0, 1.2, width=2 * math.pi, bottom=0.0, color=color, edgecolor="k", alpha=0.85)
            ax.text(0.0, 0.0, label, ha="center", va="center", fontsize=8)
    for r in report["runs"]:
        goal = r.get("goal_rover")
        if goal:
            ax.plot(math.atan2(goal[1], goal[0]), math.hypot(*goal), "o" if r["passed"] else "x",
                    color="k" if r["passed"] else "red", markersize=3)
    ax.set_rmax(4.5)
    ax.set_title("ARC_TO / ARC_UNTIL_TO pass rate by goal region (rover frame, forward up)")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def plot_error_histograms(report: dict[str, Any], path: Path) -> None:
    """Pointing error (deg) and position error (m) histograms, one row per terrain."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    terrains = [row["id"] for row in report["by_terrain"]] or ["none"]
    fig, axes = plt.subplots(len(terrains), 2, figsize=(9, 2.3 * len(terrains)), squeeze=False)
    for i, terrain in enumerate(terrains):
        runs = [r for r in report["runs"] if r["terrain"] == terrain]
        pointing = [math.degrees(abs(r["pointing_error_rad"])) for r in runs
                    if r["pointing_error_rad"] is not None]
        position = [r["position_error_m"] for r in runs if r["position_error_m"] is not None]
        axes[i][0].hist(pointing, bins=20, color="tab:blue")
        axes[i][0].set_xlabel("|pointing error| (deg, truth)")
        axes[i][0].set_ylabel(f"{terrain}\nruns")
        axes[i][1].hist(position, bins=20, color="tab:orange")
        axes[i][1].set_xlabel("distance to goal at the end (m, truth)")
    fig.suptitle("End-pose errors per terrain")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_steer(report: dict[str, Any], path: Path) -> None:
    """Steer degrees per run against the geometric minimum of its command (firmware_model.wear)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 5))
    runs = [r for r in report["runs"]
            if r.get("steer_deg") is not None and r.get("steer_min_deg") is not None]
    for terrain in sorted({r["terrain"] for r in runs}):
        pts = [(r["steer_min_deg"], r["steer_deg"]) for r in runs if r["terrain"] == terrain]
        ax.scatter([p[0] for p in pts], [p[1] for p in pts], s=10, label=terrain)
    top = max([max(r["steer_min_deg"], r["steer_deg"]) for r in runs], default=1.0)
    ax.plot([0, top], [0, top], "k--", linewidth=0.8, label="= geometric minimum")
    ax.set_xlabel("geometric minimum of the command (deg)")
    ax.set_ylabel("steer measured by the encoders (deg)")
    ax.set_title("Steer per run against its geometric minimum")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def write_reports(report: dict[str, Any], out_dir: Path, plots: bool = True) -> dict[str, str]:
    """Write montecarlo.json, montecarlo.md, junit.xml and (with `plots`) the three PNGs; their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": out_dir / "montecarlo.json",
        "markdown": out_dir / "montecarlo.md",
        "junit": out_dir / "junit.xml",
    }
    paths["json"].write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")
    paths["markdown"].write_text(to_markdown(report))
    paths["junit"].write_text(to_junit(report))
    if plots:
        for name, plot in (("regions", plot_region_map), ("errors", plot_error_histograms),
                           ("steer", plot_steer)):
            paths[name] = out_dir / f"montecarlo-{name}.png"
            plot(report, paths[name])
    return {k: str(v) for k, v in paths.items()}
