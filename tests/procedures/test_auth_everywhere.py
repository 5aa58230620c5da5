"""--auth wherever a command starts or watches a stack: a campaign subset, a wear-study method and the
Foxglove relay against authenticated routers (zenoh usrpwd + access control), end to end; and the
commands refuse a bad --auth file as a usage error before starting anything."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from gateway.stack import Stack
from logs.foxglove_live import FoxgloveRelay
from procedures.campaign import run_campaign
from procedures.wear import METHODS, run_method
from vstb.cli import main as vstb_main
from wire.zenoh_auth import AuthFile, Credential
from wire.zenoh_config import ZenohConfigError

USERS = """\
tc:tc-secret:conductor
obs:obs-secret:observer
bed:bed-secret:testbed
"""
CAMPAIGN_SUBSET = ["T4.4/front-right", "T4.10/goal ahead, driving backward"]
"""Two short kinematic tests on one stack: a drive to a pointing, and a refusal to move."""
RELAY_WALL_S = 20.0
"""Wall bound on the relay hearing a stack's telemetry (a loaded machine starts processes slowly)."""


@pytest.fixture
def users(tmp_path: Path) -> str:
    path = tmp_path / "users.txt"
    path.write_text(USERS, encoding="utf-8")
    return str(path)


def _verdicts(logs: list[str]) -> list[dict]:
    """The verdicts the gateways recorded: the conductor published them over the authenticated router."""
    found = []
    for path in logs:
        with open(path, "rb") as f:
            for _schema, _channel, message in make_reader(f).iter_messages(topics=["/verdicts"]):
                found.append(json.loads(message.data))
    return found


def test_a_campaign_subset_with_auth_runs_end_to_end_and_records_its_verdicts(tmp_path, users) -> None:
    result = run_campaign(None, tmp_path / "campaign", plant="kinematic", seed=2, only=CAMPAIGN_SUBSET,
                          auth=users)
    assert [(r.test.test_id, r.passed, r.reason) for r in result.results] == [
        (test_id, True, "") for test_id in CAMPAIGN_SUBSET]
    moved = result.results[0].observation
    assert moved is not None and moved.path_m > 1.0  # the conductor (signed in as tc) drove the rover
    recorded = _verdicts(result.logs)
    assert [(v["test"], v["passed"]) for v in recorded] == [(test_id, True) for test_id in CAMPAIGN_SUBSET]


def test_a_wear_study_method_with_auth_runs_every_step_to_completion(tmp_path, users) -> None:
    method = next(m for m in METHODS if (m.case, m.method) == ("precision_approach", "arcs"))
    result = run_method(method, tmp_path / "wear", "kinematic", 0, "flat", auth=users)
    assert [e["kind"] for e in result.endings] == ["completed"] * len(method.steps)
    assert result.wheel_deg > 0.0 and result.distance_m > 1.0, result


def test_the_foxglove_relay_signs_in_as_an_observer_and_a_wrong_password_is_refused(tmp_path, users) -> None:
    auth = AuthFile.load(users)
    with Stack(plant="kinematic", terrain="flat", run_dir=tmp_path, auth=users) as stack:
        with pytest.raises(ZenohConfigError):  # the router refuses the session: no relay without sign-in
            FoxgloveRelay(stack.zenoh_port, port=0, credential=Credential("obs", "wrong", "observer"))
        with FoxgloveRelay(stack.zenoh_port, port=0, credential=auth.first("observer")) as relay:
            deadline = time.monotonic() + RELAY_WALL_S
            while (relay.stats.telemetry < 3 or relay.stats.truth < 3) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert relay.stats.telemetry >= 3 and relay.stats.truth >= 3, relay.stats
            assert relay.stats.dropped == 0, relay.stats.last_drop_reason


@pytest.mark.parametrize("command", [["wear-study"], ["demo"], ["campaign"]])
def test_a_missing_auth_file_is_a_usage_error_before_any_stack_starts(tmp_path, capsys, command) -> None:
    missing = tmp_path / "no-such-users.txt"
    code = vstb_main([*command, "--plant", "kinematic", "--out", str(tmp_path / "out"),
                      "--auth", str(missing)])
    assert code == 2
    assert f"--auth {missing}: cannot read it" in capsys.readouterr().err
    assert not list((tmp_path / "out").rglob("*.mcap"))


def test_the_relay_refuses_a_user_without_an_auth_file_and_an_unknown_user(tmp_path, users, capsys) -> None:
    assert vstb_main(["foxglove", "--zenoh", "7447", "--port", "0", "--user", "obs"]) == 2
    assert "--user needs --auth FILE" in capsys.readouterr().err
    assert vstb_main(["foxglove", "--zenoh", "7447", "--port", "0", "--auth", users, "--user", "nobody"]) == 2
    assert "no user 'nobody'" in capsys.readouterr().err
