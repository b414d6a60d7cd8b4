"""`--live`: a session's run log streamed to Foxglove over its WebSocket protocol (foxglove-sdk)."""

import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # foxglove_client, the tests' Foxglove client

from foxglove_client import watch  # noqa: E402

from hmi.live import LiveView
from hmi.runlog import schemas
from mimir.session import Session, SessionOptions


def test_a_live_session_streams_each_tick_as_its_run_log_has_it(tmp_path):
    got, ready = [], threading.Event()
    with Session(SessionOptions(agent="expert", live=0, run_dir=tmp_path / "run")) as session:
        client = threading.Thread(target=watch, args=(session.log.live.port, "/arm", got, ready, schemas()["/arm"][1]),
                                  daemon=True)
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
