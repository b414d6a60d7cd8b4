"""`mimir panel` and `mimir demo --gui`: a session shown in the operator panel (hmi.panel), its
frames from the scripted operator or a camera through MediaPipe."""

from __future__ import annotations

import contextlib
import ctypes.util
import os
import sys
from pathlib import Path

import numpy as np

from mimir.session import Session, SessionOptions
from models.errors import DeviceFault, UserError

NO_DISPLAY = "no display: use --screenshot PNG, or run it on a desktop"
SCREENSHOT_TICKS = 260  # ticks run before a screenshot: the demo's hand-over is under way by then


def prepare_display(screenshot: Path | None) -> None:
    """Before Qt starts: offscreen for a screenshot without a display; without a display and without
    a screenshot, one clear error (Qt would abort); on X11 the library Qt's xcb plugin needs."""
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if os.environ.get("QT_QPA_PLATFORM") == "offscreen":
        return
    if not has_display:
        if screenshot is None:
            raise UserError(NO_DISPLAY)
        os.environ["QT_QPA_PLATFORM"] = "offscreen"
        return
    if not os.environ.get("WAYLAND_DISPLAY") and ctypes.util.find_library("xcb-cursor") is None:
        raise UserError("the panel needs libxcb-cursor0 on X11 (Qt's xcb plugin): apt-get install libxcb-cursor0")


def frame_source(session: Session, camera: str, closing: contextlib.ExitStack):
    """() -> (HandFrame, RGB image of the operator camera); StopIteration at the end of the run."""
    if camera == "scripted":
        from hmi.scripted_operator import CAMERA_SIZE

        frames = session.scripted_frames()
        background = np.full((CAMERA_SIZE[1], CAMERA_SIZE[0], 3), 48, np.uint8)
        return lambda: (next(frames), background)
    from hmi.camera import is_live, open_camera
    from hmi.latest import LatestFrame
    from hmi.tracking import HandTracker, hand_frame

    device = open_camera(camera, clock=session.rig.clock)
    closing.callback(device.close)
    tracker = closing.enter_context(HandTracker())  # closed however the panel ends, as the camera is

    def read():
        frame = device.read()
        return hand_frame(frame, tracker), frame.rgb
    if not is_live(camera):
        return read  # a recording is played a frame a tick, none skipped
    latest = LatestFrame(read)  # a live camera's ticks never wait for a frame or for MediaPipe
    closing.callback(latest.close)  # first of the three: the thread stops before its camera and tracker
    return latest


def run_panel(options: SessionOptions, camera: str = "scripted", screenshot: Path | None = None,
              ticks: int = SCREENSHOT_TICKS, kind: str = "panel") -> int:
    """The loop shown in the panel; with `screenshot`, run `ticks` ticks, save a PNG and return."""
    prepare_display(screenshot)
    from PySide6 import QtCore, QtWidgets

    from hmi.panel import Panel

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    with Session(options, kind) as session, contextlib.ExitStack() as closing:
        loop = session.loop
        panel = Panel(loop.settings.thresholds)
        panel.goal_changed.connect(loop.set_goal)
        source = frame_source(session, camera, closing)
        fault: list[str] = []

        def tick() -> bool:
            try:
                frame, rgb = source()
            except StopIteration:
                return False
            except DeviceFault as error:  # the camera died: the arm holds, the operator is told
                fault.append(str(error))
                loop.stop()
                panel.state.setText(f"STOPPED: {error}")
                return False
            if panel.stopped:
                frame = type(frame)(None, frame.timestamp, frame.width, frame.height)  # the stop key: no hand
            loop.settings.thresholds = panel.thresholds
            try:
                result = session.tick(frame)
            except RuntimeError as error:  # a bus fault: the arm is held, the operator told
                fault.append(str(error))
                loop.stop()
                panel.state.setText(f"STOPPED: {error}")
                return False
            panel.show_tick(result, rgb, frame.hand, session.rig.view())
            return True

        panel.show()
        if screenshot is not None:
            for _ in range(ticks):
                if not tick():
                    break
                app.processEvents()
            screenshot.parent.mkdir(parents=True, exist_ok=True)
            panel.grab().save(str(screenshot))
            print(f"wrote {screenshot}")
        else:
            timer = QtCore.QTimer()
            timer.timeout.connect(lambda: tick() or app.quit())
            timer.start(round(loop.settings.period * 1000))
            app.exec()
    print(f"run log {session.log_path}")
    if fault:
        print(f"mimir: {fault[0]}", file=sys.stderr)
        return 2
    return 0
