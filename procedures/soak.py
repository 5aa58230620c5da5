"""Flakiness, measured: run the campaign many times with the same seed and report every test whose
verdict differs between runs, and every test whose end truth pose or end tick (the sim time its
verdict was taken at) differs: a run that did not repeat, even where the verdict held.

    python -m procedures.soak --kinematic 20 --physics 5 --jobs 2      # what `make soak` runs
    python -m procedures.soak --kinematic 3 --physics 0 --only T4.4    # a quick look
    make soak SOAK_KIN=2 SOAK_PHYS=1 SOAK_ONLY="T4.4 T4.8"              # the same through make

Writes `OUT/soak.json` and `OUT/soak.md` beside each campaign's own folder (`OUT/kinematic-01`, ...)
and exits 1 when a verdict differed between runs (0 when none did), 2 for a bad argument. SIGINT/SIGTERM
(Ctrl-C on `make soak`, `timeout`) stop the running campaign's stacks (its partial report marked
`interrupted`) and exit 130/143; soak.json and soak.md keep the campaigns finished until then.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from procedures.campaign import run_campaign
from procedures.interrupt import run_interruptible
from procedures.results import CampaignResult

PLANTS = ("kinematic", "physics")


@dataclass
class TestRecord:
    """One test across the runs of one plant: its verdict, reason and end truth pose in each run."""

    __test__ = False
    test_id: str
    verdicts: list[bool] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)
    poses: list[Any] = field(default_factory=list)
    end_sim_s: list[float] = field(default_factory=list)
    """The sim time each run's verdict was taken at (its run starts at 0 after the testbed reset)."""

    @property
    def flaky(self) -> bool:
        return len(set(self.verdicts)) > 1

    @property
    def pose_varies(self) -> bool:
        return len({json.dumps(p, sort_keys=True) for p in self.poses}) > 1

    @property
    def end_varies(self) -> bool:
        return len(set(self.end_sim_s)) > 1


@dataclass
class PlantSoak:
    """The runs of one plant and what they say per test."""

    plant: str
    runs: int = 0
    wall_s: list[float] = field(default_factory=list)
    tests: dict[str, TestRecord] = field(default_factory=dict)

    def add(self, result: CampaignResult) -> None:
        self.runs += 1
        self.wall_s.append(round(result.wall_s, 1))
        for r in result.results:
            record = self.tests.setdefault(r.test.test_id, TestRecord(r.test.test_id))
            record.verdicts.append(r.passed)
            record.reasons.append(r.reason.split("; log:")[0])
            record.poses.append(r.truth_pose)
            record.end_sim_s.append(r.sim_s)

    def summary(self) -> dict[str, Any]:
        records = list(self.tests.values())
        return {
            "plant": self.plant,
            "runs": self.runs,
            "tests": len(records),
            "verdicts": sum(len(r.verdicts) for r in records),
            "passed": sum(sum(r.verdicts) for r in records),
            "flaky": [self._flaky(r) for r in records if r.flaky],
            "always_failed": [{"test": r.test_id, "reason": r.reasons[0]}
                              for r in records if r.verdicts and not any(r.verdicts)],
            "truth_pose_varies": [r.test_id for r in records if r.pose_varies],
            "end_tick_varies": [{"test": r.test_id, "end_sim_s": sorted(set(r.end_sim_s))}
                                for r in records if r.end_varies],
            "wall_s": self.wall_s,
        }

    @staticmethod
    def _flaky(record: TestRecord) -> dict[str, Any]:
        return {"test": record.test_id, "passed": sum(record.verdicts), "of": len(record.verdicts),
                "failures": sorted({reason for ok, reason in zip(record.verdicts, record.reasons, strict=True)
                                    if not ok})}


def soak(
    runs: dict[str, int],
    out_dir: Path,
    jobs: int = 2,
    seed: int = 0,
    only: list[str] | None = None,
    say: Callable[[str], None] = print,
    after_run: Callable[[list[PlantSoak]], None] | None = None,
) -> list[PlantSoak]:
    """Run the campaign `runs[plant]` times per plant (same seed, `jobs` workers); what they say.
    `after_run(soaks so far)` after every campaign, so an interrupted soak still leaves its figures."""
    soaks: list[PlantSoak] = []
    for plant in PLANTS:
        plant_soak = PlantSoak(plant)
        for i in range(1, runs.get(plant, 0) + 1):
            started = time.monotonic()
            result = run_campaign(None, out_dir / f"{plant}-{i:02d}", plant=plant, jobs=jobs, seed=seed,
                                  only=only)
            plant_soak.add(result)
            s = result.summary
            say(f"soak {plant} run {i}/{runs[plant]}: {s['passed']}/{s['total']} passed "
                f"(wall {time.monotonic() - started:.0f} s)")
            if after_run is not None:
                after_run([*soaks, plant_soak])
        if plant_soak.runs:
            soaks.append(plant_soak)
    return soaks


def markdown(summaries: list[dict[str, Any]], command: str) -> str:
    lines = ["# Soak", "", f"`{command}`", ""]
    for s in summaries:
        lines += [f"## {s['plant']}: {s['runs']} runs of {s['tests']} tests",
                  "",
                  f"- verdicts: {s['passed']} passed of {s['verdicts']}",
                  f"- flaky verdicts (differ between runs): {len(s['flaky'])}",
                  f"- failed in every run: {len(s['always_failed'])}",
                  f"- end truth pose differs between runs: {len(s['truth_pose_varies'])}",
                  f"- verdict taken on another tick between runs: {len(s['end_tick_varies'])}",
                  f"- wall per run (s): {s['wall_s']}", ""]
        for f in s["flaky"]:
            lines.append(f"  - flaky {f['test']}: passed {f['passed']} of {f['of']}; "
                         f"failures: {'; '.join(f['failures'])}")
        for f in s["always_failed"]:
            lines.append(f"  - always failed {f['test']}: {f['reason']}")
        for t in s["truth_pose_varies"]:
            lines.append(f"  - truth pose varies: {t}")
        for t in s["end_tick_varies"]:
            ends = ", ".join(map(str, t["end_sim_s"]))
            lines.append(f"  - end tick varies: {t['test']}: verdict at sim {ends} s")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None, exit_now: Callable[[int], None] = os._exit) -> int:
    parser = argparse.ArgumentParser(prog="python -m procedures.soak", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kinematic", type=int, default=20, metavar="N", help="kinematic campaign runs")
    parser.add_argument("--physics", type=int, default=5, metavar="N", help="physics campaign runs")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", nargs="+", default=None, metavar="SCENARIO", help="as vstb campaign --only")
    parser.add_argument("--out", default="out/soak")
    args = parser.parse_args(argv)
    if args.kinematic < 0 or args.physics < 0 or args.kinematic + args.physics < 1:
        parser.error("--kinematic and --physics must be >= 0, and at least one run in all")
    if args.jobs < 1:
        parser.error("--jobs must be >= 1")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    command = " ".join(["python -m procedures.soak", *(argv if argv is not None else sys.argv[1:])])

    def write(soaks: list[PlantSoak]) -> str:
        summaries = [s.summary() for s in soaks]
        (out / "soak.json").write_text(json.dumps({"command": command, "plants": summaries}, indent=2))
        text = markdown(summaries, command)
        (out / "soak.md").write_text(text)
        return text

    def body() -> int:
        soaks = soak({"kinematic": args.kinematic, "physics": args.physics}, out, jobs=args.jobs,
                     seed=args.seed, only=args.only, after_run=write)
        print(write(soaks))
        return 1 if any(s.summary()["flaky"] for s in soaks) else 0

    return run_interruptible("soak", body, exit_now=exit_now)


if __name__ == "__main__":
    sys.exit(main())
