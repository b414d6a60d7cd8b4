"""The session runner: demo and panel on either rig, always a run log, every way out closed."""

import os

import numpy as np
import pytest

import hmi.scripted_operator as scripted_operator
from hmi.hand import Gesture
from hmi.runlog import read_log
from hmi.scripted_operator import OperatorStep
from hmi.synthetic import POSES
from hmi.zones import Zone
from mimir import session as session_module
from mimir.cli import main
from mimir.gui import NO_DISPLAY
from models.errors import InvalidValue, UserError
from rig import control_table as table
from rig.dynamixel import ALL_IDS, ticks_to_rad
from rig.emulator import BusEmulator, Servo


@pytest.fixture
def bus():
    emulated = BusEmulator([Servo(i) for i in ALL_IDS])
    yield emulated
    emulated.close()


def short_challenge():
    return [OperatorStep("no hand", None, duration=0.2),
            OperatorStep("turn left", POSES[Gesture.UNGRIP], Zone.TURN_LEFT, duration=0.8)]


def test_demo_in_the_panel_drives_the_emulated_arm_and_logs_every_tick(bus, tmp_path, monkeypatch):
    monkeypatch.setattr(scripted_operator, "challenge", short_challenge)
    start = ticks_to_rad(bus.servos[11].get(table.PRESENT_POSITION, 4, signed=True))
    assert main(["demo", "--gui", "--rig", "omx", "--port", bus.port, "--lever-port", "0", "--lever-bind", "127.0.0.1",
                 "--agent", "expert",
                 "--run-dir", str(tmp_path)]) == 0
    goal = ticks_to_rad(bus.servos[11].get(table.GOAL_POSITION, 4, signed=True))
    assert goal > start + 0.03  # joint 1 turned left on the bus, through the filter
    ticks = read_log(tmp_path / "run.mcap")["/tick"]
    assert len(ticks) >= 8 and ticks[-1]["state"] == "turn_left"  # wall-clock ticks: about 1 s of them


def test_the_panel_leaves_a_readable_log_in_its_run_dir(tmp_path):
    assert main(["panel", "--screenshot", str(tmp_path / "panel.png"), "--ticks", "6", "--agent", "expert",
                 "--run-dir", str(tmp_path / "run")]) == 0
    log = read_log(tmp_path / "run" / "run.mcap")
    assert len(log["/tick"]) == 6 and len(log["/arm"]) == 6


def test_the_panel_without_a_display_says_what_to_do(monkeypatch, capsys, tmp_path):
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM"):
        monkeypatch.delenv(name, raising=False)
    assert main(["panel", "--run-dir", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == f"mimir: {NO_DISPLAY}"
    assert not (tmp_path / "run.mcap").exists()  # refused before any rig was opened
    assert "QT_QPA_PLATFORM" not in os.environ


def test_the_panel_names_the_library_qt_lacks_on_x11(monkeypatch):
    import mimir.gui as gui

    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.delenv("QT_QPA_PLATFORM", raising=False)
    monkeypatch.setattr(gui.ctypes.util, "find_library", lambda name: None)
    with pytest.raises(UserError, match="apt-get install libxcb-cursor0"):
        gui.prepare_display(None)
    monkeypatch.setattr(gui.ctypes.util, "find_library", lambda name: f"lib{name}.so.0")
    gui.prepare_display(None)  # a desktop with the library: Qt may start


def test_a_session_that_cannot_start_releases_its_rig(monkeypatch, tmp_path):
    closed = []
    real_open = session_module.open_rig

    def recording_open(*args):
        rig = real_open(*args)
        close = rig.close
        rig.close = lambda: (closed.append(True), close())
        return rig

    monkeypatch.setattr(session_module, "open_rig", recording_open)
    with pytest.raises(InvalidValue, match="no policy"):
        session_module.Session(session_module.SessionOptions(agent="policy", policy=tmp_path / "none",
                                                             run_dir=tmp_path))
    assert closed == [True]


def test_a_user_error_is_one_line_and_a_bug_a_traceback(monkeypatch, capsys, tmp_path):
    assert main(["demo", "--goal-deg", "500", "--run-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "goal 500.0 deg" in err

    def broken(options, on_tick=None):
        return np.zeros(3)[5]  # an IndexError: a bug, not the user's
    monkeypatch.setattr(session_module, "run_demo", broken)
    with pytest.raises(IndexError):
        main(["demo", "--run-dir", str(tmp_path)])


def test_a_demo_on_an_arm_past_its_limit_brings_it_back_and_closes_everything(tmp_path, monkeypatch):
    import threading

    from models import omx
    from rig.dynamixel import rad_to_ticks

    monkeypatch.setattr(scripted_operator, "challenge", short_challenge)
    threads = threading.active_count()
    forced = BusEmulator([Servo(i, position=rad_to_ticks(2.2) if i == 12 else 2048) for i in ALL_IDS])
    try:
        code = main(["demo", "--rig", "omx", "--port", forced.port, "--lever-port", "0", "--lever-bind", "127.0.0.1",
                 "--agent", "expert",
                     "--run-dir", str(tmp_path)])
        goal = ticks_to_rad(forced.servos[12].get(table.GOAL_POSITION, 4, signed=True))
    finally:
        forced.close()
    assert code == 1  # no lever, no success: but a whole run
    assert goal <= omx.UPPER[1]  # sent back inside its limit by the filter
    assert len(read_log(tmp_path / "run.mcap")["/tick"]) >= 8
    assert threading.active_count() == threads  # the lever link's receiver is gone too


def test_the_simulated_rig_may_read_the_lever_by_the_lever_camera():
    import math

    from mimir.rigs import sim_rig
    from models import LeverSource

    rig = sim_rig(0.26, lever_source="vision")
    rig.arm.reset(rig.arm.state().q, 0.019, -0.7, lever_base_x=0.26)
    reading = rig.read_lever()
    assert reading.source is LeverSource.VISION
    assert abs(reading.angle - rig.arm.lever_angle()) < math.radians(0.3)
    assert abs(reading.position[0] - 0.26) < 0.002
    rig.close()
    with pytest.raises(InvalidValue, match="--lever-camera DEVICE go together"):  # the real rig's needs its camera
        session_module.SessionOptions(rig="omx", port="/dev/ttyUSB0", lever_source="vision")
    with pytest.raises(InvalidValue, match="lever source 'camera'"):
        session_module.SessionOptions(lever_source="camera")


def test_a_demo_on_a_varied_rig_says_how_it_varied_and_its_arm_gets_commands_late(tmp_path):
    from mimir.rigs import open_rig
    from mimir.session import SessionOptions, run_demo
    from sim.variation import WIDE, DelayedArm

    options = SessionOptions(variation=True, seed=1, run_dir=tmp_path / "run")
    drawn = WIDE.draw(np.random.default_rng(1))
    rig = open_rig(options)
    try:
        assert rig.varied.table() == drawn.table() and drawn.latency_steps > 0
        assert isinstance(rig.arm, DelayedArm) and rig.simulated.lever_base[0] != rig.lever_x
        assert rig.read_lever().position[0] == rig.lever_x  # the agent and the filter are told where it should be
    finally:
        rig.close()
    summary = run_demo(options)
    assert summary["rig_variation"] == drawn.table() and summary["collision_ticks"] == 0
    [record] = read_log(tmp_path / "run" / "run.mcap")["/rig"]  # the log says how its rig varied
    assert record == {"variation": drawn.table()}


def test_the_real_arm_is_not_varied():
    from mimir.session import SessionOptions

    with pytest.raises(InvalidValue, match="--variation varies the simulated rig"):
        SessionOptions(rig="omx", port="/dev/ttyUSB0", variation=True)
