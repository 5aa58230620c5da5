"""A minimal Foxglove WebSocket client for tests: advertise, subscribe, collect, decode (protobuf or JSON)."""

from __future__ import annotations

import base64
import json
import struct
import time
from collections.abc import Callable

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.sync.client import connect

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01


def message_class(schema_name: str, file_descriptor_set: bytes):
    """The protobuf class `schema_name` from a FileDescriptorSet (files added dependencies first)."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set)
    pool = descriptor_pool.DescriptorPool()
    pending = list(fds.file)
    while pending:
        ready = [f for f in pending if all(_known(pool, d) for d in f.dependency)]
        assert ready, f"unresolvable schema {schema_name}"
        for f in ready:
            pool.Add(f)
            pending.remove(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def _known(pool, name: str) -> bool:
    try:
        pool.FindFileByName(name)
    except KeyError:
        return False
    return True


def first_messages(url: str, topics: tuple[str, ...],
                   accept: Callable[[str, object], bool] = lambda topic, message: True, *,
                   pump: Callable[[], None] = lambda: None, wait_s: float = 120.0) -> dict[str, object]:
    """Subscribe to `topics` at `url` and return, per topic, the first decoded message `accept` takes
    (bounded by `wait_s` wall: this fails instead of hanging, it does not time anything)."""
    with connect(url, subprotocols=SUBPROTOCOLS, open_timeout=30) as ws:
        channels: dict[str, dict] = {}
        deadline = time.monotonic() + wait_s
        while set(topics) - set(channels) and time.monotonic() < deadline:
            msg = json.loads(ws.recv(timeout=30))
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        assert set(topics) <= set(channels), f"not advertised: {set(topics) - set(channels)}"
        by_sub = {i: channels[t] for i, t in enumerate(topics, start=1)}
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": c["id"]} for i, c in by_sub.items()]}))
        classes = {t: message_class(c["schemaName"], base64.b64decode(c["schema"]))
                   for t, c in channels.items() if t in topics and c["encoding"] == "protobuf"}
        got: dict[str, object] = {}
        while set(topics) - set(got) and time.monotonic() < deadline:
            pump()
            try:
                frame = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if not isinstance(frame, bytes) or frame[0] != MESSAGE_DATA:
                continue
            sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
            topic = by_sub[sub_id]["topic"]
            payload = frame[13:]
            message = classes[topic].FromString(payload) if topic in classes else json.loads(payload)
            if topic not in got and accept(topic, message):
                got[topic] = message
        return got
