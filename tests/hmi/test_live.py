"""`--live`: a session's run log streamed to Foxglove over its WebSocket protocol (foxglove-sdk)."""

import json
import struct
import threading
import time

from websockets.sync.client import connect

from hmi.live import LiveView
from hmi.runlog import schemas
from mimir.session import Session, SessionOptions

FOXGLOVE_PROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01  # a binary frame: opcode, subscription id (u32), log time (u64), the message


def watch(port: int, topic: str, got: list, ready: threading.Event) -> None:
    """A Foxglove client: take the server's channels, subscribe to `topic`, keep its first messages."""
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
                    assert json.loads(channel["schema"]) == schemas()[topic][1]  # the run log's own schema
                    socket.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 3, "channelId": channel["id"]}]}))
                    ready.set()
            elif frame[0] == MESSAGE_DATA:
                (subscription,), (stamp,) = struct.unpack_from("<I", frame, 1), struct.unpack_from("<Q", frame, 5)
                got.append((subscription, stamp, json.loads(frame[13:])))


def test_a_live_session_streams_each_tick_as_its_run_log_has_it(tmp_path):
    got, ready = [], threading.Event()
    with Session(SessionOptions(agent="expert", live=0, run_dir=tmp_path / "run")) as session:
        client = threading.Thread(target=watch, args=(session.log.live.port, "/arm", got, ready), daemon=True)
        client.start()
        assert ready.wait(20)
        time.sleep(0.5)  # the subscription reaches the server
        frames = session.scripted_frames()
        ticks = []
        while len(got) < 3 and len(ticks) < 200:
            ticks.append(session.tick(next(frames)))
            time.sleep(0.01)
        client.join(20)
    assert len(got) == 3 and all(subscription == 3 for subscription, _, _ in got)
    stamps = {int(round(t.time * 1e9)): t for t in ticks}
    for _, stamp, message in got:
        assert message["q"] == [float(v) for v in stamps[stamp].arm.q]  # the tick of that time, as logged


def test_a_port_in_use_is_one_clear_error():
    import pytest

    from models.errors import InvalidValue

    first = LiveView(schemas(), 0)
    try:
        with pytest.raises(InvalidValue, match=f"cannot serve the live view on 127.0.0.1:{first.port}"):
            LiveView(schemas(), first.port)
    finally:
        first.close()
