"""The driver against the bus emulator, through the real dynamixel-sdk."""

import time

import numpy as np
import pytest

from mimir.cli import main
from rig import control_table as table
from rig import protocol
from rig.dynamixel import (
    ALL_IDS,
    GRIPPER_ID,
    DynamixelArm,
    DynamixelError,
    gripper_to_rad,
    rad_to_gripper,
    rad_to_ticks,
    signed,
    ticks_to_rad,
)
from rig.emulator import BusEmulator, Servo


@pytest.fixture()
def bus():
    emulated = BusEmulator([Servo(i) for i in ALL_IDS])
    yield emulated
    emulated.close()


@pytest.fixture()
def arm(bus):
    driver = DynamixelArm(bus.port)
    yield driver
    driver.close()  # after a fault it only lets go of the port (and its lock)


def test_protocol_check_values_of_the_datasheet():
    assert protocol.packet(1, protocol.PING)[-2:] == bytes([0x19, 0x4E])
    assert protocol.status(1, 0, bytes([0x06, 0x04, 0x26]))[-2:] == bytes([0x65, 0x5D])
    payload = bytes([0xFF, 0xFF, 0xFD, 0x07])
    assert protocol.stuff(payload) == bytes([0xFF, 0xFF, 0xFD, 0xFD, 0x07])
    assert protocol.unstuff(protocol.stuff(payload)) == payload
    frames = protocol.Parser().feed(protocol.packet(3, protocol.WRITE, payload) + b"\x00noise")
    assert frames == [protocol.Packet(3, protocol.WRITE, payload)]


def test_units_round_trip_and_signs():
    assert rad_to_ticks(0.0) == 2048 and ticks_to_rad(2048) == 0.0
    assert ticks_to_rad(rad_to_ticks(-1.2)) == pytest.approx(-1.2, abs=1e-3)
    assert signed(0xFFFFFFFF, 32) == -1 and signed(5, 32) == 5
    assert gripper_to_rad(-0.010) == pytest.approx(0.92) and gripper_to_rad(0.019) == pytest.approx(-1.52)
    assert rad_to_gripper(gripper_to_rad(0.004)) == pytest.approx(0.004)


def test_connect_writes_the_settings_with_torque_off_then_enables(bus, arm):
    for servo_id in ALL_IDS:
        servo = bus.servos[servo_id]
        assert servo.get(table.RETURN_DELAY, 1) == 0
        assert servo.get(table.DRIVE_MODE, 1) & table.TIME_BASED_PROFILE
        assert servo.get(table.TORQUE_ENABLE, 1) == 1
        expected = 5 if servo_id == GRIPPER_ID else 3
        assert servo.get(table.OPERATING_MODE, 1) == expected
    assert bus.servos[GRIPPER_ID].get(table.GOAL_CURRENT, 2) == 200


def test_move_is_one_packet_and_follows_the_time_profile(bus, arm):
    target = np.array([0.3, -0.6, 0.5, -0.2])
    before = bus.packets
    arm.move(target, 0.4)
    time.sleep(0.05)  # the emulator reads the bus on its own thread
    assert bus.packets == before + 1  # one sync write for all four joints
    assert bus.servos[12].get(table.PROFILE_VELOCITY, 4) == 400
    time.sleep(0.2)
    halfway = arm.state().q
    assert 0.2 < halfway[1] / target[1] < 0.8
    time.sleep(0.3)
    state = arm.state()
    np.testing.assert_allclose(state.q, target, atol=2e-3)  # negative angles come back signed
    arm.grip(0.0)
    time.sleep(0.05)
    assert arm.state().gripper == pytest.approx(0.0, abs=1e-3)


def test_targets_outside_the_limits_are_never_sent(bus, arm):
    before = bus.packets
    with pytest.raises(ValueError, match="not sent"):
        arm.move(np.array([0.0, 2.0, 0.0, 0.0]), 1.0)
    with pytest.raises(ValueError, match="not sent"):
        arm.grip(0.05)
    assert bus.packets == before


def test_a_missing_servo_is_named_at_connect():
    emulated = BusEmulator([Servo(i) for i in ALL_IDS if i != 13])
    try:
        with pytest.raises(DynamixelError, match="servo 13 did not answer"):
            DynamixelArm(emulated.port)
    finally:
        emulated.close()


def test_a_hardware_error_at_connect_names_the_servo_and_the_bit():
    servos = [Servo(i) for i in ALL_IDS]
    servos[1].set_hardware_error(1 << 5)
    emulated = BusEmulator(servos)
    try:
        with pytest.raises(DynamixelError, match="servo 12 reports a hardware error: overload"):
            DynamixelArm(emulated.port)
    finally:
        emulated.close()


def test_a_servo_that_stops_answering_stops_the_arm_with_one_error(bus, arm):
    bus.servos[14].silent = True
    with pytest.raises(DynamixelError, match="servo 14 did not answer"):
        arm.state()
    with pytest.raises(DynamixelError, match="stopped after a fault"):
        arm.move(np.zeros(4), 1.0)  # nothing more is commanded


def test_corrupt_replies_are_retried_then_refused(bus, arm):
    bus.servos[GRIPPER_ID].corrupt = True
    with pytest.raises(DynamixelError, match="servo 15 did not answer"):
        arm.grip(0.01)


def test_a_hardware_error_while_running_needs_a_reboot(bus, arm):
    bus.servos[11].set_hardware_error(1 << 2)
    with pytest.raises(DynamixelError, match="servo 11 reports a hardware error: overheating"):
        arm.state()
    arm.reboot(11)
    assert bus.servos[11].get(table.HARDWARE_ERROR, 1) == 0
    arm.close()  # the faulted driver lets go of the port, then the arm is reconnected
    reconnected = DynamixelArm(bus.port)
    reconnected.close()


def test_the_port_vanishing_stops_the_loop(bus, arm):
    bus.unplug()
    with pytest.raises(DynamixelError):
        arm.state()
    assert arm.faulted


def test_close_holds_or_goes_limp_as_configured(bus):
    holding = DynamixelArm(bus.port)
    holding.close()
    assert all(bus.servos[i].get(table.TORQUE_ENABLE, 1) == 1 for i in ALL_IDS)
    limp = DynamixelArm(bus.port, torque_off_on_close=True)
    limp.close()
    assert all(bus.servos[i].get(table.TORQUE_ENABLE, 1) == 0 for i in ALL_IDS)


def test_rig_check_lists_the_bus_and_fails_on_a_fault(bus, capsys):
    assert main(["rig", "check", "--port", bus.port]) == 0
    out = capsys.readouterr().out
    assert "5/5 servos answer" in out and "1020" in out
    bus.servos[15].set_hardware_error(1)
    bus.servos[13].silent = True
    assert main(["rig", "check", "--port", bus.port]) == 1
    out = capsys.readouterr().out
    assert "13  missing" in out and "input voltage" in out


def test_rig_check_reads_the_adapter_s_latency_timer_and_says_how_to_set_it_to_1_ms(bus, capsys, tmp_path,
                                                                                    monkeypatch):
    import os

    import rig.dynamixel

    monkeypatch.setattr(rig.dynamixel, "USB_SERIAL_DEVICES", tmp_path)  # a sysfs of one adapter: the bus's
    timer = tmp_path / os.path.basename(os.path.realpath(bus.port)) / "latency_timer"
    timer.parent.mkdir()
    timer.write_text("16\n")  # the FTDI default
    assert main(["rig", "check", "--port", bus.port]) == 0
    out = capsys.readouterr().out
    assert "latency timer: 16 ms" in out and f"echo 1 | sudo tee {timer}" in out
    timer.write_text("1\n")
    assert main(["rig", "check", "--port", bus.port]) == 0
    out = capsys.readouterr().out
    assert "latency timer: 1 ms" in out and "sudo tee" not in out


def test_rig_check_names_a_port_that_is_not_there(capsys):
    assert main(["rig", "check", "--port", "/dev/does-not-exist"]) == 2
    assert "/dev/does-not-exist" in capsys.readouterr().err


def test_ctrl_c_leaves_the_arm_in_its_configured_safe_state(bus):
    with pytest.raises(KeyboardInterrupt):
        with DynamixelArm(bus.port, torque_off_on_close=True) as arm:
            arm.move(np.array([0.2, 0.0, 0.0, 0.0]), 2.0)
            raise KeyboardInterrupt
    assert all(bus.servos[i].get(table.TORQUE_ENABLE, 1) == 0 for i in ALL_IDS)
    with pytest.raises(KeyboardInterrupt):
        with DynamixelArm(bus.port) as arm:
            arm.move(np.array([0.4, 0.0, 0.0, 0.0]), 2.0)
            time.sleep(0.3)
            raise KeyboardInterrupt
    time.sleep(0.05)
    held = bus.servos[11].get(table.GOAL_POSITION, 4)
    assert held < rad_to_ticks(0.4) - 20  # it stopped where it was instead of finishing the move
    assert all(bus.servos[i].get(table.TORQUE_ENABLE, 1) == 1 for i in ALL_IDS)


def test_bench_rig_times_the_bus_cycle(tmp_path):
    import json

    path = tmp_path / "rig.json"
    assert main(["bench", "rig", "--cycles", "20", "--json", str(path)]) == 0
    figures = json.loads(path.read_text())
    assert figures["cycles"] == 20 and 0 < figures["cycle_ms"]["p50"] <= figures["cycle_ms"]["p99"]


def test_behind_an_adapter_s_16_ms_latency_timer_every_bus_read_waits_for_it(tmp_path):
    import json

    path = tmp_path / "rig.json"
    assert main(["bench", "rig", "--cycles", "5", "--adapter-latency", "16", "--json", str(path)]) == 0
    figures = json.loads(path.read_text())
    # a cycle's two sync reads (present joints, Torque Enable) each wait out the timer
    assert figures["adapter_latency_ms"] == 16 and figures["cycle_ms"]["p50"] >= 2 * 16
    with pytest.raises(SystemExit):
        main(["bench", "rig", "--adapter-latency", "1000"])


def test_an_arm_forced_past_a_limit_can_still_be_told_to_hold():
    forced = BusEmulator([Servo(i, position=rad_to_ticks(2.2) if i == 12 else 2048) for i in ALL_IDS])
    try:
        driver = DynamixelArm(forced.port)
        assert driver.state().q[1] == pytest.approx(2.2, abs=1e-3)
        driver.stop()  # never refused: the present position is where it holds
        assert ticks_to_rad(forced.servos[12].get(table.GOAL_POSITION, 4, signed=True)) == pytest.approx(2.2, abs=1e-3)
        driver.close()
        assert forced.servos[12].get(table.TORQUE_ENABLE, 1) == 1
    finally:
        forced.close()


def test_a_second_program_on_the_arm_s_port_is_refused_before_it_sends_a_byte(bus, arm):
    """Today's defect: a second program's connect turned the torque off under a running demo."""
    from rig.dynamixel import survey

    sent = bus.packets
    with pytest.raises(DynamixelError, match=f"serial port {bus.port} is in use by another program"):
        DynamixelArm(bus.port)
    with pytest.raises(DynamixelError, match="is in use by another program"):
        survey(bus.port)  # mimir rig check says so too
    assert bus.packets == sent  # nothing reached the bus
    assert all(bus.servos[i].get(table.TORQUE_ENABLE, 1) == 1 for i in ALL_IDS)
    arm.close()
    second = DynamixelArm(bus.port)  # once the first lets go, the port is free
    second.close()


def test_a_servo_that_reboots_mid_run_stops_the_arm_within_one_cycle_naming_it(bus, arm):
    """A brown-out reboots a servo: its torque drops and no alert bit is raised (the defect: the loop
    went on commanding a limp joint for 20 s and more)."""
    arm.state()
    bus.servos[13].reboot()  # as the servo does on a brown-out
    with pytest.raises(DynamixelError, match="servo 13 has lost its torque"):
        arm.state()  # the very next cycle
    assert arm.faulted and all(bus.servos[i].get(table.TORQUE_ENABLE, 1) == 1 for i in ALL_IDS if i != 13)
    with pytest.raises(DynamixelError, match="stopped after a fault"):
        arm.move(np.zeros(4), 1.0)  # nothing more is commanded


@pytest.mark.parametrize("late", [1, 3])
def test_a_servo_answering_late_at_connect_is_not_taken_for_a_hardware_error(late):
    bus = BusEmulator([Servo(i) for i in ALL_IDS])
    bus.servos[13].late, bus.servos[13].late_by = late, 0.05  # its first replies come after the driver gave up
    try:
        if late == 1:  # once: the late reply is thrown away, the retry answered, the arm connected
            DynamixelArm(bus.port).close()
        else:  # every try: said so, not read as the next reply (it was "overheating, motor encoder, ...")
            with pytest.raises(DynamixelError, match="servo 13 answers a ping too late.*latency timer"):
                DynamixelArm(bus.port)
    finally:
        bus.close()


def test_a_stalled_joint_is_held_and_named_after_0_3_s_of_straining_and_a_free_move_is_not(bus, arm):
    import time

    from rig.dynamixel import STALL_TIME

    start = arm.state().q
    target = start + np.array([0.0, 0.3, 0.0, 0.0])
    arm.move(target, 0.5)  # a free move: the servos draw nothing like their limit
    for _ in range(40):
        arm.state()
        time.sleep(0.02)
    assert arm.faulted is None
    bus.servos[12].blocked = True  # something holds joint 2 where it is
    arm.move(start, 0.5)
    began = time.monotonic()
    with pytest.raises(DynamixelError, match=r"joint 2 \(servo 12\) is stalled: it draws 3.2 A"):
        while time.monotonic() - began < 2.0:
            arm.state()
            time.sleep(0.02)
    assert STALL_TIME <= time.monotonic() - began < STALL_TIME + 0.7  # the cycles after 0.3 s of straining
    def held() -> bool:  # a sync write has no reply: the emulator may take it a moment after the driver sent it
        return all(bus.servos[i].get(table.GOAL_POSITION, 4, signed=True) ==
                   bus.servos[i].get(table.PRESENT_POSITION, 4, signed=True) for i in (11, 12, 13, 14))
    deadline = time.monotonic() + 2.0
    while not held() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert held()
    with pytest.raises(DynamixelError, match="stopped after a fault"):
        arm.move(start, 0.5)
