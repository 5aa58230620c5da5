"""The Foxglove view of a run: `<run>.foxglove.mcap`, derived from the raw MCAP after it is closed.

The recorder's MCAP is the raw record (wall-clock log times, every frame as the 14-byte `vstb.can`
record, JSON as published); nothing here runs in the control tick. When the log closes (the gateway
calls `derive_foxglove` after `Recorder.close()`; `vstb review LOG --foxglove OUT` does it for any log)
this module reads it once and writes a second MCAP that Foxglove opens with docs/foxglove-layout.json:

- **Log time = testbed (sim) time**, ns from the testbed's time 0, so Foxglove's timeline is testbed time.
  Each message's MCAP `publish_time` is the other clock: the wall time (ns since the Unix epoch) at which
  the gateway recorded it; JSON messages also carry it as `wall_time_ns`.
- A message that carries testbed time (`time_s`: telemetry, truth, IMU, VO, commands, events) keeps it.
  A CAN frame, a verdict and anything else without it gets the time of the first telemetry recorded at or
  after it: a status frame of tick k arrives before SYNC(k), the tick's commands are sent before its
  telemetry is recorded, so each frame lands on the tick it fed or came from.
- The same scene topics as the live relay (logs/foxglove_scene.py: /pose/estimate, /pose/truth, /tf,
  /scene, /rover/drive, /rover/steer, /events), in foxglove-sdk types (protobuf) where the SDK has one.
- One typed channel per DBC message, `/can/<NAME>` (e.g. `/can/DRIVE_STATUS_LF`), JSON with a JSON schema
  generated from the DBC: every signal with its unit, minimum and maximum (cantools), plus `dir` (rx: from
  the testbed, tx: from the gateway), `id`, `time_s`, `wall_time_ns`. Frames the DBC does not know, or of
  the wrong length, are counted in `DeriveResult.undecodable` and left out (they stay in the raw log).
- /telemetry, /commands, /verdicts, /imu, /vo as recorded (JSON), on testbed time.
- Attachments: the DBC (`vstb.dbc`) and the rover's URDF (`rover.urdf`), so an old log stays decodable.

The file is written under a temporary name and renamed when complete: a derivation cut short leaves no
half file, and the raw log is never touched.
"""

from __future__ import annotations

import bisect
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
from mcap.records import Message
from mcap.writer import CompressionType, Writer

from logs import foxglove_scene as scene
from logs import schemas
from logs.errors import LogError, LogInputError
from logs.export import _scan
from wire.codec import DEFAULT_DBC_PATH, Codec

URDF_PATH = Path(__file__).resolve().parents[1] / "vstb_sim" / "rover.urdf"
"""The rover model the emulator's physics plant loads (generated from firmware_model.geometry by
vstb_sim/urdf.py). Read here as a file, never imported: logs sits below vstb_sim."""
SUFFIX = ".foxglove.mcap"
DBC_MEDIA_TYPE = "text/x-dbc"
URDF_MEDIA_TYPE = "application/xml"
COPIED_TOPICS = ("/telemetry", "/commands", "/verdicts", "/imu", "/vo")
_CAN_DIR = {"/can/rx": "rx", "/can/tx": "tx"}
_USED_TOPICS = frozenset({*_CAN_DIR, *COPIED_TOPICS, "/truth", "/events"})


class DeriveError(LogError, RuntimeError):
    """The raw MCAP cannot be read, or the derived one cannot be written; the message names the file."""


@dataclass
class DeriveResult:
    """What one derivation wrote: the file, messages per topic, what was left out, and its cost."""

    path: str
    messages: dict[str, int] = field(default_factory=dict)
    undecodable: int = 0
    """Raw CAN records the DBC could not decode (unknown id, wrong length, bad record)."""
    truncated: bool = False
    """The raw MCAP had no footer (a killed gateway): derived from its complete chunks."""
    seconds: float = 0.0
    """Wall time the derivation took (s)."""
    attachments: tuple[str, ...] = ()


def contract_files(dbc_path: str = DEFAULT_DBC_PATH, urdf_path: str | os.PathLike[str] = URDF_PATH,
                   ) -> list[tuple[str, str, bytes]]:
    """(name, media type, bytes) of the DBC and the URDF, the attachments of both MCAPs (a missing
    file is left out)."""
    out = []
    for name, media_type, path in (("vstb.dbc", DBC_MEDIA_TYPE, dbc_path),
                                   ("rover.urdf", URDF_MEDIA_TYPE, urdf_path)):
        try:
            out.append((name, media_type, Path(path).read_bytes()))
        except OSError:
            continue
    return out


def derived_path(raw_path: str | os.PathLike[str]) -> Path:
    """`out/x/gateway-....mcap` -> `out/x/gateway-....foxglove.mcap`."""
    p = Path(raw_path)
    return p.with_name(p.stem + SUFFIX)


def can_schema(codec: Codec, name: str) -> dict:
    """The JSON schema of `/can/<name>`, generated from the DBC: each signal's unit, minimum, maximum."""
    message = codec.database.get_message_by_name(name)
    properties: dict[str, Any] = {
        "time_s": {"type": "number", "description": "testbed time (s) of the tick the frame belongs to"},
        "wall_time_ns": {"type": "integer",
                         "description": "gateway receive/send time, ns since the Unix epoch"},
        "dir": {"type": "string", "enum": ["rx", "tx"],
                "description": "rx: from the testbed; tx: from the gateway"},
        "id": {"type": "integer", "const": message.frame_id},
    }
    for signal in message.signals:
        prop: dict[str, Any] = {"type": "number"}
        if signal.unit:
            prop["unit"] = signal.unit
        if signal.minimum is not None:
            prop["minimum"] = float(signal.minimum)
        if signal.maximum is not None:
            prop["maximum"] = float(signal.maximum)
        description = signal.comment if isinstance(signal.comment, str) else ""
        if signal.unit:
            description = f"{description} ({signal.unit})".strip()
        if description:
            prop["description"] = description
        if signal.choices:
            prop["enum_names"] = {str(int(k)): str(v) for k, v in signal.choices.items()}
        properties[signal.name] = prop
    return {"title": f"vstb.can.{name}", "type": "object",
            "description": f"{name} (0x{message.frame_id:03X}) decoded through {Path(codec.dbc_path).name}",
            "properties": properties}


_ENCODER = json.JSONEncoder(separators=(",", ":"), default=str)
"""One encoder for every message (json.dumps with options builds one per call)."""


class _Out:
    """Collects derived messages, then writes them sorted by testbed time."""

    def __init__(self) -> None:
        self.items: list[tuple[int, int, int, str, bytes]] = []
        self.schemas: dict[str, tuple[str, str, bytes, str]] = {}

    def channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                message_encoding: str) -> None:
        self.schemas.setdefault(topic, (schema_name, schema_encoding, schema_data, message_encoding))

    def typed(self, topic: str, message: Any, sim_ns: int, wall_ns: int) -> None:
        """A foxglove-sdk message (protobuf)."""
        if topic not in self.schemas:
            schema = type(message).get_schema()
            self.channel(topic, schema.name, schema.encoding, bytes(schema.data), "protobuf")
        self.items.append((sim_ns, wall_ns, len(self.items), topic, bytes(message.encode())))

    def json(self, topic: str, obj: dict, sim_ns: int, wall_ns: int) -> None:
        self.items.append((sim_ns, wall_ns, len(self.items), topic, _ENCODER.encode(obj).encode()))


def _time_s(obj: Any) -> float | None:
    if not isinstance(obj, dict):
        return None
    value = obj.get("time_s")
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value)


def derive_foxglove(raw_path: str | os.PathLike[str], out_path: str | os.PathLike[str] | None = None, *,
                    dbc_path: str = DEFAULT_DBC_PATH, urdf_path: str | os.PathLike[str] = URDF_PATH,
                    ) -> DeriveResult:
    """Read the raw MCAP at `raw_path` and write its Foxglove view to `out_path` (default
    `derived_path(raw_path)`); see the module docstring for what it holds."""
    started = time.perf_counter()
    raw = Path(raw_path)
    out = Path(out_path) if out_path is not None else derived_path(raw)
    if out.resolve() == raw.resolve():
        raise LogInputError(f"the Foxglove view must not overwrite the raw log {raw}")
    codec = Codec(dbc_path)
    records: list[tuple[str, Message]] = []

    def take(topic: str | None, message: Message) -> None:
        if topic in _USED_TOPICS:  # /can/decoded, /tf, /pose/* and /mavlink/raw are rebuilt or not needed
            records.append((topic, message))

    try:
        footer = _scan(raw, take)
    except LogError:
        raise
    except Exception as exc:
        raise DeriveError(f"cannot read {raw}: {type(exc).__name__}: {exc}") from exc
    result = DeriveResult(path=str(out), truncated=not footer)
    records.sort(key=lambda r: r[1].log_time)
    decoded: list[tuple[str, int, dict | None]] = []
    tick_walls: list[int] = []
    tick_times: list[float] = []
    for topic, message in records:
        obj = None
        if topic not in _CAN_DIR:
            try:
                obj = json.loads(message.data)
            except ValueError:
                obj = None
        decoded.append((topic, message.log_time, obj))
        if topic == "/telemetry" and _time_s(obj) is not None:
            tick_walls.append(message.log_time)
            tick_times.append(_time_s(obj))  # type: ignore[arg-type]

    def sim_of(wall_ns: int, obj: Any) -> float:
        own = _time_s(obj)
        if own is not None:
            return own
        if not tick_walls:
            return (wall_ns - records[0][1].log_time) * 1e-9 if records else 0.0
        i = min(bisect.bisect_left(tick_walls, wall_ns), len(tick_walls) - 1)
        return tick_times[i]

    o = _Out()
    state = scene.SceneState()
    topics_by_name = {t.name: t for t in schemas.TOPICS}
    for name in COPIED_TOPICS:
        topic = topics_by_name[name]
        o.channel(name, topic.schema_name, "jsonschema", schemas.schema_bytes(topic), "json")
    for kind in scene.ACTUATOR_FIELDS:
        o.channel(f"/rover/{kind}", f"vstb.{kind.capitalize()}Plot", "jsonschema",
                  json.dumps(scene.actuator_schema(kind)).encode(), "json")
    for name in codec.message_names:
        o.channel(f"/can/{name}", f"vstb.can.{name}", "jsonschema",
                  json.dumps(can_schema(codec, name)).encode(), "json")
    raw_by_index = [m for _t, m in records]
    for index, (topic, wall_ns, obj) in enumerate(decoded):
        if topic in _CAN_DIR:
            _can(o, codec, result, topic, raw_by_index[index].data, wall_ns, sim_of(wall_ns, None))
            continue
        if not isinstance(obj, dict):
            continue
        t_s = sim_of(wall_ns, obj)
        t_ns = scene.sim_ns(t_s)
        if topic in COPIED_TOPICS:
            o.json(topic, {**obj, "wall_time_ns": wall_ns}, t_ns, wall_ns)
        if topic == "/telemetry":
            _telemetry(o, state, obj, t_ns, wall_ns)
        elif topic == "/truth":
            pose = state.on_truth(obj)
            if pose is not None:
                o.typed("/pose/truth", scene.pose_in_frame(pose), t_ns, wall_ns)
                o.typed("/tf", scene.transforms(pose, scene.TRUTH_FRAME), t_ns, wall_ns)
        elif topic == "/events":
            event = obj.get("event") if isinstance(obj.get("event"), dict) else obj
            t_ns = scene.sim_ns(_time_s(event) if _time_s(event) is not None else t_s)
            o.typed("/events", scene.event_log(event), t_ns, wall_ns)
    _write(o, out, codec, urdf_path, result)
    result.seconds = time.perf_counter() - started
    return result


def _telemetry(o: _Out, state: scene.SceneState, telemetry: dict, t_ns: int, wall_ns: int) -> None:
    pose = scene.estimate_pose(telemetry)
    if pose is None:
        return
    o.typed("/pose/estimate", scene.pose_in_frame(pose), t_ns, wall_ns)
    o.typed("/tf", scene.transforms(pose, scene.ESTIMATE_FRAME), t_ns, wall_ns)
    update = state.update(telemetry)
    if update is not None:
        o.typed("/scene", update, t_ns, wall_ns)
    for kind in scene.ACTUATOR_FIELDS:
        plot = scene.actuator_plot(kind, telemetry)
        if plot is not None:
            o.json(f"/rover/{kind}", {**plot, "wall_time_ns": wall_ns}, t_ns, wall_ns)


def _can(o: _Out, codec: Codec, result: DeriveResult, topic: str, blob: bytes, wall_ns: int,
         t_s: float) -> None:
    try:
        rec = schemas.unpack_can(blob)
    except ValueError:
        result.undecodable += 1
        return
    if rec.flags:  # extended, remote or error frames are not the DBC's (classic 11-bit data frames)
        result.undecodable += 1
        return
    d = codec.decode(can.Message(arbitration_id=rec.arbitration_id, data=rec.data, dlc=rec.dlc,
                                 is_extended_id=False))
    if d is None:
        result.undecodable += 1
        return
    obj: dict[str, Any] = {"time_s": t_s, "wall_time_ns": wall_ns, "dir": _CAN_DIR[topic], "id": d.frame_id}
    obj.update(d.signals)
    o.json(f"/can/{d.name}", obj, scene.sim_ns(t_s), wall_ns)


def _write(o: _Out, out: Path, codec: Codec, urdf_path: str | os.PathLike[str], result: DeriveResult) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".part")
    try:
        with open(tmp, "wb") as f:
            writer = Writer(f, compression=CompressionType.LZ4)
            writer.start(profile="", library="vstb-foxglove-derive")
            channel_ids: dict[str, int] = {}
            for topic, (schema_name, schema_encoding, data, message_encoding) in o.schemas.items():
                schema_id = writer.register_schema(schema_name, schema_encoding, data)
                channel_ids[topic] = writer.register_channel(topic, message_encoding, schema_id)
            o.items.sort(key=lambda item: (item[0], item[1], item[2]))
            for sim_ns, wall_ns, _seq, topic, data in o.items:
                writer.add_message(channel_ids[topic], sim_ns, data, wall_ns)
                result.messages[topic] = result.messages.get(topic, 0) + 1
            now = time.time_ns()
            attached = []
            for name, media_type, data in contract_files(codec.dbc_path, urdf_path):
                writer.add_attachment(now, 0, name, media_type, data)
                attached.append(name)
            writer.finish()
        os.replace(tmp, out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise DeriveError(f"cannot write the Foxglove view {out}: {exc}") from exc
    result.attachments = tuple(attached)
