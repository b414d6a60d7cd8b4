"""The cooperation loop on the real arm's driver, against the Dynamixel bus emulator on a pty."""

import numpy as np
import pytest

from hmi.hand import Gesture
from hmi.loop import HandFrame
from hmi.synthetic import POSES, landmarks
from hmi.zones import Zone, zone_centre
from mimir.rigs import omx_rig
from mimir.session import build_loop
from rig import control_table as table
from rig.dynamixel import ALL_IDS, DynamixelError, ticks_to_rad
from rig.emulator import BusEmulator, Servo


@pytest.fixture()
def rig():
    bus = BusEmulator([Servo(i) for i in ALL_IDS])
    made = omx_rig(bus.port, lever_port=0, lever_bind="127.0.0.1")
    yield bus, made
    made.close()
    bus.close()


def frame(rig, gesture, zone):
    hand = landmarks(POSES[gesture], zone_centre(zone, 640, 480), 0.6, 640, 480)
    return HandFrame(hand, rig.clock(), 640, 480)


def test_the_loop_turns_the_real_arm_and_stops_it_on_a_bus_fault(rig):
    bus, made = rig
    loop, _ = build_loop(made, agent="expert")
    start = made.arm.state().q.copy()
    for _ in range(12):
        tick = loop.tick(frame(made, Gesture.UNGRIP, Zone.TURN_LEFT))
    assert tick.state.value == "turn_left"
    goal = ticks_to_rad(bus.servos[11].get(table.GOAL_POSITION, 4, signed=True))
    assert goal > start[0] + 0.05  # joint 1's goal went left, through the filter, on the bus
    bus.servos[12].silent = True
    with pytest.raises(DynamixelError, match="servo 12"):
        for _ in range(3):
            loop.tick(frame(made, Gesture.UNGRIP, Zone.TURN_LEFT))
    loop.stop()  # the driver already stopped the arm: nothing more is sent, nothing raised
    with pytest.raises(DynamixelError, match="stopped after a fault"):
        made.arm.move(np.zeros(4), 1.0)


def test_the_panel_on_the_real_arm_needs_its_port(capsys, tmp_path):
    from mimir.cli import main

    assert main(["panel", "--rig", "omx", "--screenshot", str(tmp_path / "p.png")]) == 2
    assert "--port" in capsys.readouterr().err


def test_the_panel_runs_on_the_emulated_arm(tmp_path):
    from mimir.cli import main

    bus = BusEmulator([Servo(i) for i in ALL_IDS])
    try:
        path = tmp_path / "panel.png"
        assert main(["panel", "--rig", "omx", "--port", bus.port, "--lever-port", "0", "--lever-bind", "127.0.0.1",
                 "--agent", "expert",
                     "--screenshot", str(path), "--ticks", "4", "--run-dir", str(tmp_path)]) == 0
        assert path.read_bytes()[:4] == b"\x89PNG"
    finally:
        bus.close()


def test_the_real_rig_builds_no_simulator(rig, monkeypatch):
    import sim.arm

    def refused(*_, **__):
        raise AssertionError("a simulated arm was built on the real rig")

    monkeypatch.setattr(sim.arm.SimArm, "__init__", refused)
    _, made = rig
    for agent in ("auto", "policy", "expert"):  # the expert plans on the rig file's model, simulating nothing
        loop, name = build_loop(made, agent=agent)
        assert name.startswith("policy") == (agent != "expert")
    assert loop.collisions() == 0  # a real rig has no simulator to count contacts with


def test_a_silent_lever_is_explained_after_a_while_and_then_now_and_again():
    from mimir.rigs import SILENCE_REPORTED, SilenceReport

    now = [0.0]
    said = []
    report = SilenceReport(lambda: "12 lever datagrams arrived and 12 failed their tag", said.append, lambda: now[0])
    for step in range(int(4 * SILENCE_REPORTED / 0.05)):  # a silent lever, read every 50 ms
        now[0] = step * 0.05
        report(silent=True)
    assert len(said) == 3 and said[0].startswith(f"lever silent for {SILENCE_REPORTED:.0f} s: 12 lever datagrams")
    report(silent=False)  # a reading: the count starts again
    now[0] += SILENCE_REPORTED / 2
    report(silent=True)
    assert len(said) == 3


def test_a_bus_too_slow_for_the_control_period_stops_the_session_in_one_line_naming_the_fix(tmp_path, capsys):
    from mimir.cli import main

    slow = BusEmulator([Servo(i) for i in ALL_IDS], adapter_latency=0.016)  # an FTDI adapter left at 16 ms
    try:
        assert main(["demo", "--rig", "omx", "--port", slow.port, "--lever-port", "0", "--lever-bind", "127.0.0.1",
                     "--run-dir", str(tmp_path / "run")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "a bus cycle on" in err and "latency timer" in err
        assert not (tmp_path / "run" / "run.mcap").exists()
    finally:
        slow.close()


def test_the_pacer_keeps_ticks_a_period_apart_whatever_their_work_and_does_not_make_up_a_late_one():
    from mimir.rigs import Pacer

    now, sleeps = [0.0], []

    def sleep(seconds):
        sleeps.append(round(seconds, 6))
        now[0] += seconds
    pace = Pacer(clock=lambda: now[0], sleep=sleep)
    ends = []
    for work in (0.002, 0.010, 0.003, 0.080, 0.004, 0.001):  # s of each tick's work; the fourth is late
        now[0] += work
        pace(0.05)
        ends.append(round(now[0], 6))
    # on the grid 0.052, 0.102, 0.152; the late tick ends at 0.232 with no wait, and the grid goes on from it
    assert ends == [0.052, 0.102, 0.152, 0.232, 0.282, 0.332]
    assert sleeps[3] == 0.0
