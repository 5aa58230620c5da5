"""docs/foxglove-layout.json: current with its generator, and every panel names a topic and field we write."""

from __future__ import annotations

import json

from firmware_model import geometry
from logs import foxglove_scene as scene
from logs.foxglove_layout import LAYOUT_PATH, layout_json
from wire.codec import Codec


def _panels(node: dict) -> list[dict]:
    if node.get("type") == "panel":
        return [node]
    return [p for item in node.get("items", []) for p in _panels(item["content"])]


def test_the_shipped_layout_is_the_generated_one() -> None:
    assert LAYOUT_PATH.read_text() == layout_json(), "run: python -m logs.foxglove_layout"


def test_every_panel_names_what_the_relay_and_the_view_write() -> None:
    panels = {p["panelType"]: p for p in _panels(json.loads(LAYOUT_PATH.read_text())["content"])}
    assert {"ThreeDee", "Plot", "RawMessages", "Log"} <= set(panels)
    plots = [p for p in _panels(json.loads(LAYOUT_PATH.read_text())["content"]) if p["panelType"] == "Plot"]
    codec = Codec()
    seen_fields = set()
    for plot in plots:
        for series in plot["config"]["paths"]:
            topic, _, rest = series["value"].partition(".")  # topics have no dots; fields follow the first
            if topic.startswith("/rover/"):
                kind = topic.removeprefix("/rover/")
                field, name = rest.split(".")
                assert field in scene.actuator_schema(kind)["properties"], series
                assert name in scene.ACTUATOR_NAMES[kind], series
            else:
                assert topic.startswith("/can/"), series
                message = codec.database.get_message_by_name(topic.removeprefix("/can/"))
                assert rest in {s.name for s in message.signals}, series
            seen_fields.add(series["value"])
    assert {f"/rover/drive.rate_rad_s.{w}" for w in geometry.WHEELS} <= seen_fields
    assert {f"/rover/steer.angle_cmd_rad.{c}" for c in geometry.STEERED} <= seen_fields
    three_d = panels["ThreeDee"]["config"]
    assert set(three_d["topics"]) == {"/scene", "/pose/estimate", "/pose/truth"}
    assert (three_d["followTf"], three_d["fixedFrame"]) == (scene.ESTIMATE_FRAME, scene.WORLD_FRAME)
    assert panels["RawMessages"]["config"]["topicPath"] == "/telemetry"
    assert panels["Log"]["config"]["topicToRender"] == "/events"
