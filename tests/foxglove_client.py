"""A Foxglove WebSocket client for the tests of the live views (hmi.live): subscribe to a topic and
keep its first messages."""

import json
import struct
import threading
import time

from websockets.sync.client import connect

FOXGLOVE_PROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01  # a binary frame: opcode, subscription id (u32), log time (u64), the message


def watch(port: int, topic: str, got: list, ready: threading.Event, schema: dict | None = None) -> None:
    """Take the server's channels, subscribe to `topic` (its JSON schema `schema`, if given), keep its
    first three messages in `got` as (subscription, stamp, message); `ready` set once subscribed."""
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[FOXGLOVE_PROTOCOL], open_timeout=10) as socket:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and len(got) < 3:
            try:
                frame = socket.recv(timeout=0.5)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                text = json.loads(frame)
                if text.get("op") == "advertise":
                    channel = next(c for c in text["channels"] if c["topic"] == topic)
                    assert schema is None or json.loads(channel["schema"]) == schema
                    socket.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 3, "channelId": channel["id"]}]}))
                    ready.set()
            elif frame[0] == MESSAGE_DATA:
                (subscription,), (stamp,) = struct.unpack_from("<I", frame, 1), struct.unpack_from("<Q", frame, 5)
                got.append((subscription, stamp, json.loads(frame[13:])))
