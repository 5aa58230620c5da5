"""Campaign reports: report.json for machines, report.md for people, junit.xml for CI.

report.json (site frame, m and rad):

    {"matrix": {"name", "path", "terrain"}, "plant", "seed", "jobs", "wall_s", "sim_s",
     "interrupted": null | "SIGINT" | "SIGTERM", "not_run": [test ids without a result],
     "summary": {"total", "passed", "failed", "by_table": {"3": {...}, "4": {...}, "6": {...}}},
     "tests": [{"id", "table", "scenario", "scenario_title", "name", "command", "args",
                "goal": {"name", "rover", "site"}, "expected", "tolerances", "observed", "checks",
                "passed", "reason", "truth_pose": {"x", "y", "heading"},
                "steer": {"measured_deg", "commanded_deg", "minimum_deg", "over_minimum"} | null,
                "log", "sim_s", "wall_s"}],
     "logs": [MCAP paths]}
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

from procedures.results import CampaignResult

TABLE_TITLES = {3: "Table 3: ARC_TO", 4: "Table 4: ARC_UNTIL_TO", 6: "Section 6: panic button and umbilical"}


def report_dict(result: CampaignResult) -> dict[str, Any]:
    """The report.json object."""
    by_table: dict[str, dict[str, int]] = {}
    for r in result.results:
        row = by_table.setdefault(str(r.test.table), {"total": 0, "passed": 0, "failed": 0})
        row["total"] += 1
        row["passed" if r.passed else "failed"] += 1
    return {
        "matrix": {
            "name": result.matrix.name,
            "path": str(result.matrix.path),
            "terrain": result.matrix.terrain,
        },
        "plant": result.plant,
        "seed": result.seed,
        "jobs": result.jobs,
        "wall_s": round(result.wall_s, 3),
        "sim_s": round(result.sim_s, 3),
        "interrupted": result.interrupted,
        "not_run": result.not_run,
        "summary": {**result.summary, "by_table": by_table},
        "tests": [r.as_dict() for r in result.results],
        "logs": result.logs,
    }


def _fmt_pose(pose: dict[str, float] | None) -> str:
    if not pose:
        return "-"
    return f"({pose['x']:.2f}, {pose['y']:.2f}) {math.degrees(pose['heading']):.1f}°"


def _fmt_goal(goal: dict[str, Any]) -> str:
    rover = goal.get("rover")
    if not rover:
        return "-"
    name = f"{goal['name']} " if goal.get("name") else ""
    return f"{name}({rover[0]:.2f}, {rover[1]:.2f})"


def _fmt_steer(steer: dict[str, Any] | None) -> str:
    """Measured steer / geometric minimum (ratio), deg; "-" for tests without one."""
    if not steer or steer.get("measured_deg") is None:
        return "-"
    if steer.get("minimum_deg") is None:
        return f"{steer['measured_deg']:.1f} / -"
    ratio = steer.get("over_minimum")
    return f"{steer['measured_deg']:.1f} / {steer['minimum_deg']:.1f}" + (
        f" ({ratio:.2f})" if ratio is not None else "")


def steer_summary(report: dict[str, Any]) -> str:
    """One line on the steer of the ARC_TO / ARC_UNTIL_TO tests against their geometric minimum."""
    rows = [t for t in report["tests"] if (t.get("steer") or {}).get("over_minimum") is not None]
    if not rows:
        return "No ARC_TO or ARC_UNTIL_TO test completed with a steer to set beside its minimum."
    ratios = sorted(t["steer"]["over_minimum"] for t in rows)
    worst = max(rows, key=lambda t: t["steer"]["over_minimum"])
    measured = sum(t["steer"]["measured_deg"] for t in rows)
    minimum = sum(t["steer"]["minimum_deg"] for t in rows)
    return (
        f"Steer of the {len(rows)} ARC_TO / ARC_UNTIL_TO tests that steered: {measured:.1f} deg measured "
        f"against a geometric minimum of {minimum:.1f} deg ({measured / minimum:.3f}); per test median "
        f"{ratios[len(ratios) // 2]:.3f}, worst {worst['steer']['over_minimum']:.3f} ({worst['id']})."
    )


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def report_markdown(report: dict[str, Any]) -> str:
    """report.md: a summary, a table per paper table, and each failure spelled out."""
    s = report["summary"]
    lines = [
        f"# V&V campaign: {report['matrix']['name']}",
        "",
        f"Plant **{report['plant']}**, terrain **{report['matrix']['terrain']}**, seed {report['seed']}, "
        f"{report['jobs']} job(s). Wall {report['wall_s']:.1f} s, sim {report['sim_s']:.1f} s.",
        "",
        f"**{s['passed']} of {s['total']} tests passed, {s['failed']} failed.**",
        "",
    ]
    if report.get("interrupted"):
        lines += [f"**Interrupted by {report['interrupted']}: a partial report; "
                  f"{len(report.get('not_run') or [])} test(s) not run.**", ""]
    lines += [
        "Goals are in the rover frame at the start of each test (x forward, y right, m); poses are the "
        "emulator's truth in the site frame at the end of the test. Steer: what the test's ARC_TO or "
        "ARC_UNTIL_TO spent on the four steer actuators (encoders, deg) / the geometric minimum of its "
        "arc from the corners' start angles (ratio).",
        "",
        steer_summary(report),
    ]
    tables = sorted({t["table"] for t in report["tests"]})
    for table in tables:
        rows = [t for t in report["tests"] if t["table"] == table]
        counts = s["by_table"].get(str(table), {})
        lines += [
            "",
            f"## {TABLE_TITLES.get(table, f'Table {table}')} "
            f"({counts.get('passed', 0)}/{counts.get('total', 0)})",
            "",
            "| N | scenario | test | goal | expected | result | truth pose | steer / min [deg] | reason |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for t in rows:
            expected = ", ".join(f"{k}={v}" for k, v in t["expected"].items())
            verdict = "PASS" if t["passed"] else "**FAIL**"
            reason = "" if t["passed"] else _md_escape(t["reason"])[:300]
            lines.append(
                f"| {t['scenario']} | {_md_escape(t['scenario_title'])} | {_md_escape(t['name'])} | "
                f"{_fmt_goal(t['goal'])} | {_md_escape(expected)} | {verdict} | "
                f"{_fmt_pose(t['truth_pose'])} | {_fmt_steer(t.get('steer'))} | "
                f"{reason} |"
            )
    failures = [t for t in report["tests"] if not t["passed"]]
    if failures:
        lines += ["", "## Failures", ""]
        for t in failures:
            lines += [
                f"### {t['id']}",
                "",
                f"- command: `{t['command']} {json.dumps(t['args'])}`",
                f"- reason: {t['reason']}",
                f"- log: `{t['log']}`",
                "",
            ]
            for check in t["checks"]:
                if not check["passed"]:
                    lines.append(
                        f"  - {check['predicate']}: expected {check['expected']}; seen {check['seen']}"
                    )
    lines += ["", "## Logs", ""] + [f"- `{path}`" for path in report["logs"]]
    return "\n".join(lines) + "\n"


def junit_classname(scenario_id: str, title: str) -> str:
    """`T3_4 Forward, achieve heading`: Jenkins splits a classname at its last '.' into package and
    class ("T3.4 title" showed as package "T3", class "4 title"), so every '.' becomes '_'."""
    return f"{scenario_id} {title}".replace(".", "_")


def report_junit(report: dict[str, Any]) -> str:
    """junit.xml: one testsuite per table, one testcase per test, failures with their reason."""
    suites = ET.Element(
        "testsuites",
        name=f"vstb campaign {report['matrix']['name']}",
        tests=str(report["summary"]["total"]),
        failures=str(report["summary"]["failed"]),
        time=f"{report['wall_s']:.3f}",
    )
    for table in sorted({t["table"] for t in report["tests"]}):
        rows = [t for t in report["tests"] if t["table"] == table]
        suite = ET.SubElement(
            suites,
            "testsuite",
            name=TABLE_TITLES.get(table, f"Table {table}"),
            tests=str(len(rows)),
            failures=str(sum(not t["passed"] for t in rows)),
            time=f"{sum(t['wall_s'] for t in rows):.3f}",
        )
        for t in rows:
            case = ET.SubElement(
                suite,
                "testcase",
                classname=junit_classname(t["scenario_id"], t["scenario_title"]),
                name=t["name"],
                time=f"{t['wall_s']:.3f}",
            )
            if not t["passed"]:
                failure = ET.SubElement(case, "failure", message=t["reason"][:500])
                failure.text = json.dumps({"checks": t["checks"], "log": t["log"]}, indent=1)
            out = ET.SubElement(case, "system-out")
            out.text = f"truth pose {_fmt_pose(t['truth_pose'])}; sim {t['sim_s']:.1f} s; log {t['log']}"
    ET.indent(suites)
    return ET.tostring(suites, encoding="unicode", xml_declaration=True) + "\n"


def write_reports(result: CampaignResult) -> dict[str, str]:
    """Write report.json, report.md and junit.xml into the campaign's out_dir; their paths by kind."""
    out = Path(result.out_dir)
    report = report_dict(result)
    paths = {"json": out / "report.json", "markdown": out / "report.md", "junit": out / "junit.xml"}
    paths["json"].write_text(json.dumps(report, indent=1, default=str) + "\n")
    paths["markdown"].write_text(report_markdown(report))
    paths["junit"].write_text(report_junit(report))
    return {kind: str(path) for kind, path in paths.items()}


def summary_line(report: dict[str, Any]) -> str:
    s = report["summary"]
    text = (
        f"campaign {report['matrix']['name']} on {report['plant']}: {s['passed']}/{s['total']} passed, "
        f"{s['failed']} failed (wall {report['wall_s']:.1f} s, sim {report['sim_s']:.1f} s)"
    )
    if report.get("interrupted"):
        text += f"; INTERRUPTED by {report['interrupted']}, {len(report.get('not_run') or [])} not run"
    return text
