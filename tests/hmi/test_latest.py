"""A camera and its tracker off the control tick (hmi.latest)."""

import threading
import time

import pytest

from hmi.latest import LatestFrame
from models.errors import DeviceFault


def test_the_tick_takes_the_newest_result_at_once_while_a_slow_tracker_works():
    produced = []

    def slow_read():  # a frame and MediaPipe slowed to 80 ms
        time.sleep(0.08)
        produced.append(len(produced))
        return produced[-1], time.monotonic()
    latest = LatestFrame(slow_read)
    try:
        first = latest()  # waits for the first result
        waits = []
        for _ in range(20):
            began = time.monotonic()
            result = latest()
            waits.append(time.monotonic() - began)
            time.sleep(0.01)
        assert result[0] > first[0]  # newer results came meanwhile
        assert max(waits) < 0.06  # less than the tracker's 80 ms: never waited for one
    finally:
        latest.close()


@pytest.mark.parametrize("failure", [DeviceFault("the camera is gone"), StopIteration()])
def test_a_camera_s_failure_reaches_the_tick(failure):
    calls = threading.Event()

    def read():
        if calls.is_set():
            raise failure
        calls.set()
        return 1, 0.0
    latest = LatestFrame(read)
    try:
        deadline = time.monotonic() + 5
        with pytest.raises(type(failure)):
            while time.monotonic() < deadline:
                latest()
                time.sleep(0.01)
    finally:
        latest.close()


def test_a_camera_that_never_gives_a_frame_is_one_clear_error():
    latest = LatestFrame(lambda: time.sleep(5) or (1, 0.0), first_timeout=0.2)
    try:
        with pytest.raises(DeviceFault, match="no frame within 0.2 s"):
            latest()
    finally:
        latest._stop.set()


def test_bench_hmi_intervals_times_the_arm_s_commands_with_the_camera_in_the_tick_and_in_a_thread(tmp_path):
    import json

    from mimir.cli import main

    path = tmp_path / "intervals.json"
    assert main(["bench", "hmi", "--intervals", "1", "--slow-ms", "80", "--run-dir", str(tmp_path / "runs"),
                 "--json", str(path)]) == 0
    figures = json.loads(path.read_text())
    ticked, threaded = figures["in the tick"], figures["in a thread"]
    assert ticked["p50"] >= 80.0  # each tick waited for the camera
    assert threaded["p50"] < 80.0 and threaded["ticks"] > ticked["ticks"]  # none did
