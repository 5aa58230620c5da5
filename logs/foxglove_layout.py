"""docs/foxglove-layout.json, generated with foxglove-sdk's layout types from the topics this package writes.

One layout for both sources, the live relay (`vstb foxglove`) and a run's Foxglove view
(`LOG.foxglove.mcap`): a 3D panel (the scene, both poses, following the rover estimate in the z-up world
frame), a Plot of the wheel rates (measured and commanded), a Plot of the steer angles (measured and
commanded), a Plot of the drive currents from the per-DBC-message channels (`/can/DRIVE_STATUS_*`, in the
recorded view only), Raw Messages on /telemetry and the Log panel on /events. The plot series are built from
`geometry.WHEELS` / `STEERED`, so they name exactly the fields the plot messages carry.

`python -m logs.foxglove_layout` rewrites the file; a test checks it is current.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import foxglove.layouts as fl

from firmware_model import geometry
from logs import foxglove_scene as scene
from wire.codec import DRIVE_STATUS

LAYOUT_PATH = Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json"
SCENE_TOPICS = ("/scene", "/pose/estimate", "/pose/truth", "/tf")
"""What the 3D panel shows (/tf is read by every 3D panel for the frames)."""


def _series(path: str, label: str, dashed: bool = False) -> fl.PlotSeries:
    return fl.PlotSeries(value=path, label=label, enabled=True, timestamp_method="receiveTime",
                         line_style="dashed" if dashed else None)


def layout() -> fl.Layout:
    """The shipped layout (log time = testbed time in both sources, so `receiveTime` is testbed time)."""
    three_d = fl.ThreeDeePanel(title="rover, goal, waydisc, umbilical", config=fl.ThreeDeeConfig(
        follow_tf=scene.ESTIMATE_FRAME, fixed_frame=scene.WORLD_FRAME, follow_mode="follow-position",
        topics={
            "/scene": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
            "/pose/estimate": fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color="#2f80ed"),
            "/pose/truth": fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color="#27ae60"),
        }))
    wheels = fl.PlotPanel(title="wheel rate (rad/s): measured, commanded dashed", config=fl.PlotConfig(paths=[
        *(_series(f"/rover/drive.rate_rad_s.{w}", w) for w in geometry.WHEELS),
        *(_series(f"/rover/drive.rate_cmd_rad_s.{w}", f"{w} cmd", dashed=True) for w in geometry.WHEELS),
    ]))
    steer = fl.PlotPanel(title="steer angle (rad): measured, commanded dashed", config=fl.PlotConfig(paths=[
        *(_series(f"/rover/steer.angle_rad.{c}", c) for c in geometry.STEERED),
        *(_series(f"/rover/steer.angle_cmd_rad.{c}", f"{c} cmd", dashed=True) for c in geometry.STEERED),
    ]))
    currents = fl.PlotPanel(title="drive current (A), from the DBC channels (recorded view)",
                            config=fl.PlotConfig(paths=[
                                _series(f"/can/{DRIVE_STATUS[w]}.CURRENT", w) for w in geometry.WHEELS]))
    raw = fl.RawMessagesPanel(title="telemetry", config=fl.RawMessagesConfig(topic_path="/telemetry"))
    log = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render="/events"))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=wheels), fl.SplitItem(proportion=1, content=steer),
        fl.SplitItem(proportion=1, content=currents), fl.SplitItem(proportion=1, content=raw),
        fl.SplitItem(proportion=1, content=log)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d), fl.SplitItem(proportion=2, content=right)]))


def layout_json() -> str:
    """The layout as the file holds it: the SDK's JSON, indented for review."""
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


def main() -> int:
    LAYOUT_PATH.write_text(layout_json())
    print(f"wrote {LAYOUT_PATH}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
