"""MCAP topics, their schemas, and the message builders the recorder and the review share.

Every topic is JSON (schema encoding `jsonschema`) except the raw CAN topics, which use the
compact binary `vstb.can` record below: at 8,000 frames/s a fixed 14-byte struct costs far
less than JSON, and the review decodes it with the same DBC the gateway uses.

Foxglove's well-known JSON schemas (foxglove.Log, foxglove.PoseInFrame, foxglove.FrameTransform)
are used where Foxglove has a panel for them; extra fields (`time_s`, `event`) are allowed by
JSON schema and ignored by Foxglove.
"""

from __future__ import annotations

import functools
import json
import math
import struct
from dataclasses import dataclass

from logs.errors import LogInputError

# ---------------------------------------------------------------------------------------------
# Raw CAN: the "vstb.can" binary record.

CAN_RECORD = struct.Struct("<IBB8s")
"""arbitration_id (uint32), flags (uint8), dlc (uint8), data (8 bytes, zero padded): 14 bytes."""

CAN_FLAG_EXTENDED = 0x01
CAN_FLAG_REMOTE = 0x02
CAN_FLAG_ERROR = 0x04

CAN_SCHEMA_NAME = "vstb.can"
CAN_SCHEMA_ENCODING = "vstb.can"
CAN_MESSAGE_ENCODING = "vstb.can"
CAN_SCHEMA_TEXT = (
    "vstb.can: one classic CAN frame, little-endian struct '<IBB8s' (14 bytes): "
    "uint32 arbitration_id; uint8 flags (0x01 extended id, 0x02 remote, 0x04 error frame); "
    "uint8 dlc (0-8); uint8 data[8] (first dlc bytes valid, rest zero). "
    "The MCAP log_time is the bus receive (rx) or send (tx) time in ns since the Unix epoch."
)


@dataclass(frozen=True)
class CanRecord:
    """One raw CAN frame as stored on /can/rx and /can/tx."""

    arbitration_id: int
    dlc: int
    data: bytes
    flags: int = 0


def pack_can(arbitration_id: int, data: bytes, flags: int = 0) -> bytes:
    """Pack one frame into the 14-byte `vstb.can` record (data longer than 8 bytes is refused)."""
    if len(data) > 8:
        raise LogInputError(f"CAN data is {len(data)} bytes; a classic frame carries at most 8")
    return CAN_RECORD.pack(arbitration_id, flags, len(data), bytes(data).ljust(8, b"\0"))


def unpack_can(blob: bytes) -> CanRecord:
    """Unpack a `vstb.can` record; raises ValueError naming the size or DLC that is wrong."""
    if len(blob) != CAN_RECORD.size:
        raise LogInputError(f"vstb.can record is {len(blob)} bytes, expected {CAN_RECORD.size}")
    arbitration_id, flags, dlc, data = CAN_RECORD.unpack(blob)
    if dlc > 8:
        raise LogInputError(f"vstb.can record has dlc {dlc} > 8")
    return CanRecord(arbitration_id=arbitration_id, dlc=dlc, data=data[:dlc], flags=flags)


# ---------------------------------------------------------------------------------------------
# JSON schemas.

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
}
_VEC3 = {
    "type": "object",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
}
_QUAT = {
    "type": "object",
    "properties": {
        "x": {"type": "number"},
        "y": {"type": "number"},
        "z": {"type": "number"},
        "w": {"type": "number"},
    },
}

FOXGLOVE_LOG = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "level": {
            "type": "integer",
            "description": "0 UNKNOWN, 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL",
            "enum": [0, 1, 2, 3, 4, 5],
        },
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
}

FOXGLOVE_POSE_IN_FRAME = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}},
    },
}

FOXGLOVE_FRAME_TRANSFORM = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VEC3,
        "rotation": _QUAT,
    },
}


def _object_schema(title: str, description: str, properties: dict) -> dict:
    return {"title": title, "description": description, "type": "object", "properties": properties}


VSTB_CAN_DECODED = _object_schema(
    "vstb.CanDecoded",
    "One CAN frame decoded through wire/vstb.dbc (physical units per the DBC).",
    {
        "dir": {"type": "string", "enum": ["rx", "tx"]},
        "name": {"type": "string"},
        "id": {"type": "integer"},
        "signals": {"type": "object"},
    },
)
VSTB_IMU = _object_schema(
    "vstb.Imu",
    "One MAVLink IMU sample (body RNAV frame, rad/s, m/s^2, rad; time_s on the testbed clock).",
    {
        "time_s": {"type": "number"},
        "gyro_rad_s": {"type": "array", "items": {"type": "number"}},
        "accel_m_s2": {"type": "array", "items": {"type": "number"}},
        "roll_rad": {"type": "number"},
        "pitch_rad": {"type": "number"},
    },
)
VSTB_VO = _object_schema(
    "vstb.VoFix",
    "One visual-odometry fix (site frame, m, rad).",
    {
        "time_s": {"type": "number"},
        "x_m": {"type": "number"},
        "y_m": {"type": "number"},
        "heading_rad": {"type": "number"},
    },
)
VSTB_COMMAND = _object_schema(
    "vstb.Command",
    "A command request with its immediate reply (kind 'request'), or a later outcome "
    "(kind started/completed/faulted/rejected) of a command_id.",
    {
        "kind": {"type": "string"},
        "time_s": {"type": ["number", "null"]},
        "client": {"type": ["string", "null"]},
        "command": {"type": ["string", "null"]},
        "args": {"type": ["object", "null"]},
        "reply": {"type": ["object", "null"]},
        "command_id": {"type": ["integer", "null"]},
        "reason": {"type": "string"},
    },
)
VSTB_TELEMETRY = _object_schema(
    "vstb.Telemetry",
    "The gateway's per-tick telemetry, exactly as published on zenoh vstb/telemetry.",
    {"time_s": {"type": "number"}, "tick": {"type": "integer"}, "pose": {"type": "object"}},
)
VSTB_VERDICT = _object_schema(
    "vstb.Verdict",
    "A procedure verdict as published on zenoh vstb/verdict.",
    {"test": {"type": "string"}, "passed": {"type": "boolean"}, "reason": {"type": "string"}},
)
VSTB_MAVLINK_RAW = _object_schema(
    "vstb.MavlinkRaw",
    "One MAVLink 2 frame exactly as received on the IMU link (good CRC; junk and bad frames are counted, "
    "not kept). time_s: the testbed time (s) of the last tick the gateway ran when it arrived; "
    "wall_time_ns: its receive time, ns since the Unix epoch (the .tlog export's timestamp).",
    {
        "time_s": {"type": "number"},
        "wall_time_ns": {"type": "integer"},
        "sysid": {"type": "integer"},
        "compid": {"type": "integer"},
        "msgid": {"type": "integer"},
        "name": {"type": "string"},
        "data": {"type": "string", "description": "the whole frame, header to CRC (and signature), hex"},
    },
)
VSTB_TRUTH = _object_schema(
    "vstb.Truth",
    "Emulator ground truth as published on zenoh vstb/sim/truth (site frame, m, rad).",
    {"time_s": {"type": "number"}, "x": {"type": "number"}, "y": {"type": "number"}},
)


@dataclass(frozen=True)
class Topic:
    """One MCAP topic: its name, schema name and JSON schema (None for the binary CAN record)."""

    name: str
    schema_name: str
    schema: dict | None


TOPICS: tuple[Topic, ...] = (
    Topic("/can/rx", CAN_SCHEMA_NAME, None),
    Topic("/can/tx", CAN_SCHEMA_NAME, None),
    Topic("/can/decoded", "vstb.CanDecoded", VSTB_CAN_DECODED),
    Topic("/imu", "vstb.Imu", VSTB_IMU),
    Topic("/vo", "vstb.VoFix", VSTB_VO),
    Topic("/mavlink/raw", "vstb.MavlinkRaw", VSTB_MAVLINK_RAW),
    Topic("/commands", "vstb.Command", VSTB_COMMAND),
    Topic("/events", "foxglove.Log", FOXGLOVE_LOG),
    Topic("/pose/estimate", "foxglove.PoseInFrame", FOXGLOVE_POSE_IN_FRAME),
    Topic("/pose/truth", "foxglove.PoseInFrame", FOXGLOVE_POSE_IN_FRAME),
    Topic("/tf", "foxglove.FrameTransform", FOXGLOVE_FRAME_TRANSFORM),
    Topic("/telemetry", "vstb.Telemetry", VSTB_TELEMETRY),
    Topic("/truth", "vstb.Truth", VSTB_TRUTH),
    Topic("/verdicts", "vstb.Verdict", VSTB_VERDICT),
)
TOPIC_NAMES: frozenset[str] = frozenset(t.name for t in TOPICS)


def schema_bytes(topic: Topic) -> bytes:
    """The schema data as registered in the MCAP."""
    if topic.schema is None:
        return CAN_SCHEMA_TEXT.encode()
    return json.dumps(topic.schema, separators=(",", ":")).encode()


# ---------------------------------------------------------------------------------------------
# Message builders (plain dicts, serialised by the writer thread).

SITE_FRAME = "site"
"""The site frame (x north, y east, z down), parent of the rover frames."""
WORLD_FRAME = "world"
"""z-up frame for Foxglove's 3D panel: world -> site is a half turn about x."""
ESTIMATE_FRAME = "rover_estimate"
TRUTH_FRAME = "rover_truth"

LOG_LEVEL = {"UNKNOWN": 0, "DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "FATAL": 5}
EVENT_LEVEL = {"faulted": 4, "panic": 4, "rejected": 3, "reset": 3}
"""foxglove.Log level per event kind; anything else is INFO."""


def foxglove_time(time_ns: int) -> dict:
    """A foxglove `time` from ns since the Unix epoch."""
    return {"sec": time_ns // 1_000_000_000, "nsec": time_ns % 1_000_000_000}


def quaternion(roll_rad: float, pitch_rad: float, yaw_rad: float) -> dict:
    """Quaternion {x, y, z, w} of intrinsic Z-Y-X (yaw, pitch, roll) Euler angles (rad)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return {
        "x": sr * cp * cy - cr * sp * sy,
        "y": cr * sp * cy + sr * cp * sy,
        "z": cr * cp * sy - sr * sp * cy,
        "w": cr * cp * cy + sr * sp * sy,
    }


def yaw_of(q: dict) -> float:
    """Yaw (heading, rad) of a quaternion {x, y, z, w} (Z-Y-X convention)."""
    return math.atan2(2 * (q["w"] * q["z"] + q["x"] * q["y"]), 1 - 2 * (q["y"] ** 2 + q["z"] ** 2))


def pose_in_frame(
    time_ns: int, x_m: float, y_m: float, heading_rad: float, *, z_m: float = 0.0,
    roll_rad: float = 0.0, pitch_rad: float = 0.0, time_s: float | None = None,
) -> dict:
    """foxglove.PoseInFrame of a rover pose in the site frame; `time_s` is the testbed time."""
    return {
        "timestamp": foxglove_time(time_ns),
        "frame_id": SITE_FRAME,
        "pose": {
            "position": {"x": x_m, "y": y_m, "z": z_m},
            "orientation": quaternion(roll_rad, pitch_rad, heading_rad),
        },
        "time_s": time_s,
    }


def frame_transform(time_ns: int, child: str, x_m: float, y_m: float, heading_rad: float, *,
                    z_m: float = 0.0, roll_rad: float = 0.0, pitch_rad: float = 0.0,
                    parent: str = SITE_FRAME) -> dict:
    """foxglove.FrameTransform placing `child` in `parent` (m, rad)."""
    return {
        "timestamp": foxglove_time(time_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": {"x": x_m, "y": y_m, "z": z_m},
        "rotation": quaternion(roll_rad, pitch_rad, heading_rad),
    }


def world_to_site(time_ns: int) -> dict:
    """The static z-up world -> z-down site transform (half turn about x) for Foxglove's 3D panel."""
    return {
        "timestamp": foxglove_time(time_ns),
        "parent_frame_id": WORLD_FRAME,
        "child_frame_id": SITE_FRAME,
        "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
        "rotation": {"x": 1.0, "y": 0.0, "z": 0.0, "w": 0.0},
    }


def event_log(time_ns: int, event: dict, name: str = "gateway") -> dict:
    """foxglove.Log of one model event dict; the event itself rides along under `event`."""
    kind = str(event.get("kind", ""))
    parts = [kind]
    if event.get("command"):
        parts.append(str(event["command"]))
    if event.get("command_id") is not None:
        parts.append(f"#{event['command_id']}")
    if event.get("reason"):
        parts.append(f": {event['reason']}")
    return {
        "timestamp": foxglove_time(time_ns),
        "level": EVENT_LEVEL.get(kind, LOG_LEVEL["INFO"]),
        "message": " ".join(parts),
        "name": name,
        "file": "",
        "line": 0,
        "event": event,
    }


@functools.cache
def mavlink_names() -> dict[int, str]:
    """MAVLink message id -> name, common dialect (the one the IMU link speaks); loaded on first use."""
    from pymavlink.dialects.v20 import common as mavlink2

    return {msgid: cls.msgname for msgid, cls in mavlink2.mavlink_map.items()}


def mavlink_raw(frame: bytes, time_s: float, wall_time_ns: int) -> dict:
    """The /mavlink/raw message of one MAVLink 2 frame (header fields read from its bytes; the bytes
    are hexed by the writer thread, off the tick)."""
    msgid = int.from_bytes(frame[7:10], "little") if len(frame) >= 10 else -1
    return {"time_s": time_s, "wall_time_ns": wall_time_ns, "sysid": frame[5] if len(frame) > 5 else -1,
            "compid": frame[6] if len(frame) > 6 else -1, "msgid": msgid,
            "name": mavlink_names().get(msgid, f"UNKNOWN_{msgid}"), "data": bytes(frame)}
