import math

import numpy as np
from test_loop import Recorder, frame, make_loop

from hmi.hand import Gesture
from hmi.panel import GREEN, GREY, Panel, draw_workspace
from hmi.synthetic import POSES, landmarks
from hmi.zones import Zone, zone_centre
from mimir.cli import main


def test_the_panel_shows_the_gesture_the_state_and_the_filter(qtbot):
    arm, loop = make_loop(Recorder())
    panel = Panel()
    qtbot.addWidget(panel)
    for _ in range(4):
        tick = loop.tick(frame(arm, Gesture.GRIP))
    hand = landmarks(POSES[Gesture.GRIP], zone_centre(Zone.MISC, 640, 480), 0.6, 640, 480)
    panel.show_tick(tick, np.zeros((480, 640, 3), np.uint8), hand)
    assert GREEN in panel.indicators[Gesture.GRIP].styleSheet()
    assert GREY in panel.indicators[Gesture.STOP].styleSheet()
    assert panel.state.text().startswith("GRIP")
    assert "clearance" in panel.safety.text()
    with qtbot.waitSignal(panel.goal_changed) as signal:
        panel.goal.setValue(-30.0)
        [b for b in panel.findChildren(type(panel.stop_button)) if b.text() == "Set goal"][0].click()
    assert math.isclose(signal.args[0], math.radians(-30.0))
    panel.stop_button.click()
    assert panel.stopped
    arm.close()


def test_the_skeleton_is_drawn_over_the_camera_image():
    from PySide6 import QtWidgets

    QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    hand = landmarks(POSES[Gesture.UNGRIP], (0.5, 0.5), 0.5, 640, 480)
    image = draw_workspace(np.zeros((480, 640, 3), np.uint8), hand)
    x, y = (hand.landmarks[8, :2] * [640, 480]).astype(int)
    assert image.pixelColor(x, y).red() > 150  # a landmark dot at the index fingertip
    assert image.pixelColor(5, 5).red() == 0  # far from the zones and the hand: the camera image


class _Interrupted(Exception):
    pass


class _HandInterruptedMidDrawing:
    """A hand whose landmarks are asked for while the zones are painted: an interrupt (Ctrl-C) there."""

    @property
    def landmarks(self):
        raise _Interrupted


def test_drawing_cut_short_leaves_no_painter_open_on_a_freed_image():
    import gc

    import pytest
    from PySide6 import QtWidgets

    QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    for _ in range(3):  # with the painter left open, freeing its image crashes the process
        with pytest.raises(_Interrupted):
            draw_workspace(np.zeros((48, 64, 3), np.uint8), _HandInterruptedMidDrawing())
        gc.collect()
    assert draw_workspace(np.zeros((48, 64, 3), np.uint8), None).width() == 64


def test_panel_screenshot_writes_a_png(tmp_path):
    path = tmp_path / "panel.png"
    assert main(["panel", "--screenshot", str(path), "--ticks", "5", "--agent", "expert",
                 "--run-dir", str(tmp_path)]) == 0
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_hmi_writes_its_figures(tmp_path):
    import json

    path = tmp_path / "hmi.json"
    assert main(["bench", "hmi", "--frames", "8", "--agent", "expert", "--json", str(path),
                 "--run-dir", str(tmp_path / "run")]) == 0
    figures = json.loads(path.read_text())
    assert figures["frames"] == 8
    assert figures["total_ms"]["p50"] >= figures["mediapipe_ms"]["p50"] > 0
    assert 0 < figures["mediapipe_share"] < 1
