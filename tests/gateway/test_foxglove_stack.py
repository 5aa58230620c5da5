"""`vstb foxglove` against a real stack (kinematic emulator and gateway processes): a WebSocket client sees
the rover, the umbilical from the emulator's anchor and the truth pose, from the real zenoh payloads."""

from __future__ import annotations

import pytest

from gateway.stack import Stack
from logs.foxglove_live import FoxgloveRelay
from tests.logs.foxglove_client import first_messages
from wire.netns import namespaces_supported

pytestmark = [pytest.mark.netns,
              pytest.mark.skipif(not namespaces_supported()[0], reason=namespaces_supported()[1])]


def _has_umbilical(topic: str, message) -> bool:
    return topic != "/scene" or any(e.id == "umbilical" for e in message.entities)


def test_the_relay_shows_a_running_stack(tmp_path) -> None:
    with Stack(plant="kinematic", run_dir=tmp_path, anchor=(-1.0, 2.0),
               start_pose=(0.5, 0.0, 0.0)) as stack, FoxgloveRelay(stack.zenoh_port, port=0) as relay:
        got = first_messages(f"ws://127.0.0.1:{relay.port}", ("/scene", "/pose/truth", "/rover/drive"),
                             _has_umbilical)
        assert relay.stats.dropped == 0
    assert set(got) == {"/scene", "/pose/truth", "/rover/drive"}
    entities = {e.id: e for e in got["/scene"].entities}
    assert {"rover", "umbilical"} <= set(entities)
    anchor, rover = entities["umbilical"].lines[0].points
    assert (anchor.x, anchor.y) == (-1.0, 2.0)
    assert (rover.x, rover.y) == pytest.approx((0.5, 0.0), abs=0.05)
    truth = got["/pose/truth"].pose.position
    assert (truth.x, truth.y) == pytest.approx((0.5, 0.0), abs=0.05)
    assert set(got["/rover/drive"]["rate_rad_s"]) == {"LF", "LM", "LR", "RF", "RM", "RR"}
