"""`DynamixelArm`: the real OpenManipulator-X behind the `Arm` interface, over ROBOTIS's dynamixel-sdk.

Bus (FACTS §2): IDs 11-14 are joints 1-4, 15 the gripper; Protocol 2.0 at 1 Mbps.
On connect: ping every ID and check the model (1020, XM430-W350), check hardware error bits,
then with torque off write the EEPROM: return delay 0, time-based profile (Drive Mode bit 2, so a
move's duration is Profile Velocity in ms and its ramp Profile Acceleration), position mode for the
joints and current-based position for the gripper (goal current 200 units, as ROBOTIS does), then
torque on. `move` is one sync write (profile and goal position of all four joints in one packet);
`state` one sync read (current, velocity, position of all five); each servo's status in it carries
the hardware-alert bit, so a fault is seen on the next read.
Units: one place, the functions below. Joint angle 0 rad = tick 2048, 0.0015339808 rad a tick.
Gripper: the finger position in metres maps linearly onto the gripper servo's angle,
-0.010 m (closed) = 0.92 rad and 0.019 m (open) = -1.52 rad (one of ROBOTIS's conversions).
`close()` leaves the arm holding its position with torque on (`torque_off_on_close=True`: limp).
"""

from __future__ import annotations

import fcntl
import math
import os
import termios
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from serial import SerialException

from models import ArmState, omx
from models.errors import DeviceFault, InvalidValue
from models.profile import ACCEL_SHARE
from rig import control_table as table

CURRENT_UNIT_MA = 2.69  # Present Current's unit (XM430)
STALL_SHARE = 0.9  # of its current limit a straining joint draws
STALL_ERROR = math.radians(3.0)  # rad from its goal a straining joint stays
STALL_TIME = 0.3  # s of straining that make a stall
JOINT_IDS = (11, 12, 13, 14)
GRIPPER_ID = 15
ALL_IDS = JOINT_IDS + (GRIPPER_ID,)
RAD_PER_TICK = 0.0015339808
CENTRE_TICK = 2048
RPM_PER_UNIT = 0.229
POSITION_MODE, CURRENT_BASED_POSITION = 3, 5
GRIPPER_GOAL_CURRENT = 200
GRIPPER_CLOSED, GRIPPER_OPEN = (-0.010, 0.92), (0.019, -1.52)  # (finger m, servo rad)
RETRIES = 3
SETTLE = 0.06  # s after an unanswered packet for its late reply to arrive, before the bus is cleared
ERROR_BITS = {0: "input voltage", 2: "overheating", 3: "motor encoder", 4: "electrical shock", 5: "overload"}


class DynamixelError(DeviceFault):
    """A bus or servo fault; the arm is no longer commanded until reconnected (or rebooted)."""


class PortLock:
    """An exclusive lock on the arm's serial port (flock, as pyserial's exclusive mode takes it),
    held while a program drives the arm: a second program on the same port is refused before it
    sends a byte, so it cannot turn the torque off under the first."""

    def __init__(self, port: str):
        try:
            self._fd: int | None = os.open(port, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
        except OSError as error:
            raise DynamixelError(f"cannot open the Dynamixel bus on {port} ({error.strerror}); check the U2D2 "
                                 f"cable and that you may use the port (group dialout)") from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.release()
            raise DynamixelError(f"the arm's serial port {port} is in use by another program (another mimir, "
                                 f"or a ROS node); stop that one first: nothing was sent to the arm") from None

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops its lock
            self._fd = None


PORT_ERRORS = (OSError, termios.error, SerialException)  # what pyserial raises when the port vanishes
STATE_ADDRESS, STATE_LENGTH = table.PRESENT_CURRENT, 10  # current (2), velocity (4), position (4)


def rad_to_ticks(angle: float) -> int:
    return int(round(CENTRE_TICK + angle / RAD_PER_TICK))


def ticks_to_rad(ticks: int) -> float:
    return (ticks - CENTRE_TICK) * RAD_PER_TICK


def signed(value: int, bits: int) -> int:
    """The SDK returns reads unsigned; the control table's velocities, currents, positions are signed."""
    return value - (1 << bits) if value >= 1 << (bits - 1) else value


def gripper_to_rad(width: float) -> float:
    (w0, a0), (w1, a1) = GRIPPER_CLOSED, GRIPPER_OPEN
    return a0 + (width - w0) * (a1 - a0) / (w1 - w0)


def rad_to_gripper(angle: float) -> float:
    (w0, a0), (w1, a1) = GRIPPER_CLOSED, GRIPPER_OPEN
    return w0 + (angle - a0) * (w1 - w0) / (a1 - a0)


def error_bits(status: int) -> list[str]:
    return [name for bit, name in ERROR_BITS.items() if status >> bit & 1]


@dataclass(frozen=True)
class ServoInfo:
    servo_id: int
    model: int
    firmware: int
    voltage: float  # V
    temperature: int  # deg C
    hardware_error: list[str]
    torque: bool


class DynamixelArm:
    def __init__(self, port: str = "/dev/ttyUSB0", baudrate: int = table.BAUDRATE, torque_off_on_close: bool = False):
        from dynamixel_sdk import GroupSyncWrite, PacketHandler, PortHandler

        self.torque_off_on_close = torque_off_on_close
        self._lock = PortLock(port)  # before a byte is sent
        self.port = PortHandler(port)
        self.packets = PacketHandler(2.0)
        self.faulted: str | None = None
        self._closed = False
        self._goals: dict[int, int] = {}  # the goal positions (ticks) last sent
        self._straining: dict[int, tuple] = {}  # per joint: since when it strains, and how far from its goal then
        try:
            try:
                opened = self.port.openPort() and self.port.setBaudRate(baudrate)
            except Exception as error:  # pyserial raises its own SerialException
                raise DynamixelError(f"cannot open the Dynamixel bus on {port} ({error}); check the U2D2 cable "
                                     f"and that you may use the port (group dialout)") from None
            if not opened:
                raise DynamixelError(f"cannot open the Dynamixel bus on {port} at {baudrate} baud")
            self._motion = GroupSyncWrite(self.port, self.packets, table.PROFILE_ACCELERATION, 12)
            try:
                self._configure()
            except DynamixelError:
                self.port.closePort()
                raise
        except BaseException:
            self._lock.release()
            raise

    # --- bus primitives with bounded retries ---------------------------------------------------
    def _call(self, what: str, servo_id: int, operation):
        from dynamixel_sdk import COMM_SUCCESS

        result = error = None
        late = False
        for attempt in range(RETRIES):
            try:
                if attempt:  # a reply that comes late is read as the answer to the next packet otherwise
                    late |= self._settle()
                *value, result, error = operation()
                if attempt and result == COMM_SUCCESS:
                    self._settle()  # the retried packet's own reply may still be on its way
            except PORT_ERRORS as failure:
                self._port_gone(failure)
            if result == COMM_SUCCESS:
                if error & 0x80:
                    self._hardware_fault(servo_id)
                if error & 0x7F:
                    self._fault(f"servo {servo_id} refused {what}: {self.packets.getRxPacketError(error)}")
                return value[0] if value else None
        if late:
            self._fault(f"servo {servo_id} answers {what} too late, after the driver has given up on it, "
                        f"{RETRIES} times: set the USB adapter's latency timer to 1 ms "
                        f"(/sys/bus/usb-serial/devices/ttyUSB*/latency_timer) and check the bus's baud rate")
        self._fault(f"servo {servo_id} did not answer {what} after {RETRIES} tries "
                    f"({self.packets.getTxRxResult(result)}); check its cable and power")

    def _settle(self) -> bool:
        """Wait for a late reply and throw it away; whether one came."""
        time.sleep(SETTLE)
        came = self.port.getBytesAvailable() > 0
        self.port.clearPort()
        return came

    def _read(self, servo_id: int, address: int, size: int) -> int:
        reader = {1: self.packets.read1ByteTxRx, 2: self.packets.read2ByteTxRx, 4: self.packets.read4ByteTxRx}[size]
        return self._call(f"a read of address {address}", servo_id, lambda: reader(self.port, servo_id, address))

    def _write(self, servo_id: int, address: int, size: int, value: int) -> None:
        writer = {1: self.packets.write1ByteTxRx, 2: self.packets.write2ByteTxRx,
                  4: self.packets.write4ByteTxRx}[size]
        self._call(f"a write of address {address}", servo_id, lambda: writer(self.port, servo_id, address, value))

    def _fault(self, message: str):
        self.faulted = message
        raise DynamixelError(message)

    def _port_gone(self, failure: Exception):
        self._fault(f"the Dynamixel port {self.port.getPortName()} went away ({failure}): "
                    f"is the U2D2 still plugged in?")

    def _hardware_fault(self, servo_id: int):
        try:
            bits = self.packets.read1ByteTxRx(self.port, servo_id, table.HARDWARE_ERROR)[0]
        except PORT_ERRORS as failure:
            self._port_gone(failure)
        self._fault(f"servo {servo_id} reports a hardware error: {', '.join(error_bits(bits)) or 'unknown'}; "
                    f"fix the cause, then reboot it (DynamixelArm.reboot({servo_id}))")

    # --- set-up --------------------------------------------------------------------------------
    def _configure(self) -> None:
        for servo_id in ALL_IDS:
            model = self._call("a ping", servo_id, lambda sid=servo_id: self.packets.ping(self.port, sid))
            if model != table.MODEL_XM430_W350:
                self._fault(f"servo {servo_id} is model {model}, not an XM430-W350 ({table.MODEL_XM430_W350})")
            bits = self._read(servo_id, table.HARDWARE_ERROR, 1)
            if bits:
                self._fault(f"servo {servo_id} reports a hardware error: {', '.join(error_bits(bits))}; "
                            f"fix the cause, then reboot it")
        self._current_limit = {servo_id: self._read(servo_id, table.CURRENT_LIMIT, 2) for servo_id in JOINT_IDS}
        for servo_id in ALL_IDS:
            self._write(servo_id, table.TORQUE_ENABLE, 1, 0)
            self._write(servo_id, table.RETURN_DELAY, 1, 0)
            self._write(servo_id, table.DRIVE_MODE, 1, table.TIME_BASED_PROFILE)
            mode = CURRENT_BASED_POSITION if servo_id == GRIPPER_ID else POSITION_MODE
            self._write(servo_id, table.OPERATING_MODE, 1, mode)
        self._write(GRIPPER_ID, table.GOAL_CURRENT, 2, GRIPPER_GOAL_CURRENT)
        for servo_id in ALL_IDS:
            self._write(servo_id, table.TORQUE_ENABLE, 1, 1)

    # --- the Arm interface --------------------------------------------------------------------
    def state(self) -> ArmState:
        """The joints as the servos report them, after checking every servo still holds torque: one
        that rebooted (a brown-out drops torque and raises no alert) stops the arm at once."""
        self._check_usable()
        self._check_torque()
        data = self._sync_read()
        position = {i: signed(int.from_bytes(data[i][6:10], "little"), 32) for i in ALL_IDS}
        velocity = {i: signed(int.from_bytes(data[i][2:6], "little"), 32) for i in ALL_IDS}
        self._watch_stalls({i: signed(int.from_bytes(data[i][0:2], "little"), 16) for i in JOINT_IDS}, position)
        return ArmState(
            q=np.array([ticks_to_rad(position[i]) for i in JOINT_IDS]),
            dq=np.array([velocity[i] * RPM_PER_UNIT * 2 * math.pi / 60 for i in JOINT_IDS]),
            gripper=rad_to_gripper(ticks_to_rad(position[GRIPPER_ID])),
            timestamp=time.monotonic(),
        )

    def _watch_stalls(self, current: dict[int, int], position: dict[int, int]) -> None:
        """A joint that draws STALL_SHARE of its current limit while it stays STALL_ERROR or more from
        its goal, and gets no nearer, for STALL_TIME is stalled (blocked, or overloaded): held where
        the arm is, and one error naming it, before the servo burns."""
        now = time.monotonic()
        for joint, servo_id in enumerate(JOINT_IDS, start=1):
            goal = self._goals.get(servo_id)
            error = None if goal is None else abs(ticks_to_rad(goal) - ticks_to_rad(position[servo_id]))
            straining = (error is not None and error >= STALL_ERROR and
                         abs(current[servo_id]) >= STALL_SHARE * self._current_limit[servo_id])
            began, first_error = self._straining.get(servo_id, (None, None))
            if not straining or (first_error is not None and error < first_error - STALL_ERROR):
                self._straining[servo_id] = (now, error) if straining else (None, None)  # moving on, or at ease
                continue
            if began is None:
                self._straining[servo_id] = (now, error)
            elif now - began >= STALL_TIME:
                amps = abs(current[servo_id]) * CURRENT_UNIT_MA / 1000.0
                self._send_goals(np.array([ticks_to_rad(position[i]) for i in JOINT_IDS]), 0.001)
                self._fault(f"joint {joint} (servo {servo_id}) is stalled: it draws {amps:.1f} A and has stayed "
                            f"{math.degrees(error):.0f} deg from its goal for {STALL_TIME:g} s; the arm is held where "
                            f"it is: free the joint (something blocks it, or it carries too much), then reconnect")

    def _check_torque(self) -> None:
        torque = self._sync_read(table.TORQUE_ENABLE, 1)
        off = [servo_id for servo_id in ALL_IDS if not torque[servo_id][0]]
        if off:
            self._fault(f"servo {off[0]} has lost its torque (it rebooted: a brown-out, or its power was cut); the "
                        f"arm is stopped and the others hold: check the servo's power and cable, then reconnect")

    def _sync_read(self, address: int = STATE_ADDRESS, length: int = STATE_LENGTH) -> dict[int, bytes]:
        """One SYNC_READ of `length` bytes from `address` (the state block unless told); every servo's
        reply checked for its alert bit."""
        from dynamixel_sdk import COMM_SUCCESS

        for _ in range(RETRIES):
            replies, silent = {}, []
            try:
                self.port.clearPort()
                if self.packets.syncReadTx(self.port, address, length, list(ALL_IDS), len(ALL_IDS),
                                           False) != COMM_SUCCESS:
                    continue
                for servo_id in ALL_IDS:
                    data, result, error = self.packets.readRx(self.port, servo_id, length)
                    if result != COMM_SUCCESS:
                        silent.append(servo_id)
                        break
                    if error & 0x80:
                        self._hardware_fault(servo_id)
                    replies[servo_id] = bytes(data)
            except PORT_ERRORS as failure:
                self._port_gone(failure)
            if not silent:
                return replies
        what = "state" if address == STATE_ADDRESS else "torque"
        self._fault(f"servo {silent[0] if silent else '?'} did not answer the {what} read after {RETRIES} tries; "
                    f"check its cable and power")

    def move(self, q_target: np.ndarray, duration: float) -> None:
        self._check_usable()
        q_target = np.asarray(q_target, dtype=float)
        if q_target.shape != (4,) or not np.all(np.isfinite(q_target)) or not omx.within_limits(q_target):
            raise InvalidValue(f"joint target {q_target!r} is not 4 angles within the limits "
                             f"{omx.LOWER.round(4).tolist()} .. {omx.UPPER.round(4).tolist()}: not sent")
        if not 0.0 < duration <= 30.0:
            raise InvalidValue(f"move duration {duration} s must be in (0, 30] s")
        self._send_goals(q_target, duration)

    def _send_goals(self, q_target: np.ndarray, duration: float) -> None:
        total_ms = max(1, round(duration * 1000))
        ramp_ms = round(total_ms * ACCEL_SHARE)
        self._motion.clearParam()
        for servo_id, angle in zip(JOINT_IDS, q_target):
            data = b"".join(v.to_bytes(4, "little", signed=True) for v in (ramp_ms, total_ms, rad_to_ticks(angle)))
            self._motion.addParam(servo_id, list(data))
        self._send(self._motion, "the joint move")
        self._goals.update({servo_id: rad_to_ticks(angle) for servo_id, angle in zip(JOINT_IDS, q_target)})

    def grip(self, width: float) -> None:
        self._check_usable()
        low, high = omx.GRIPPER_RANGE
        if not low <= width <= high:
            raise InvalidValue(f"gripper position {width} m is outside [{low}, {high}] m: not sent")
        self._write(GRIPPER_ID, table.GOAL_POSITION, 4, rad_to_ticks(gripper_to_rad(width)) & 0xFFFFFFFF)

    def stop(self) -> None:
        """Hold where the arm is now: its present positions become the goals, wherever they are (an arm
        forced past a limit is told to hold there, not refused)."""
        self._check_usable()
        self._send_goals(self.state().q, 0.001)

    def __enter__(self) -> "DynamixelArm":
        return self

    def __exit__(self, *exc) -> None:
        self.close()  # also on Ctrl-C (KeyboardInterrupt): the arm is left holding, or limp, as configured

    def close(self) -> None:
        """Hold (or go limp); after a fault nothing more is sent, the port is just released. Once closed,
        closing again does nothing."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.faulted is None:
                if self.torque_off_on_close:
                    for servo_id in ALL_IDS:
                        self._write(servo_id, table.TORQUE_ENABLE, 1, 0)
                else:
                    self.stop()
        finally:
            try:
                self.port.closePort()
            except PORT_ERRORS:
                pass
            finally:
                self._lock.release()

    def reboot(self, servo_id: int) -> None:
        """Clear a servo's hardware error (the only way); the arm must be reconnected afterwards."""
        self.packets.reboot(self.port, servo_id)
        self.faulted = f"servo {servo_id} was rebooted: reconnect the arm"

    def _send(self, group, what: str) -> None:
        from dynamixel_sdk import COMM_SUCCESS

        try:
            result = group.txPacket()
        except PORT_ERRORS as failure:
            self._port_gone(failure)
        if result != COMM_SUCCESS:
            self._fault(f"{what} could not be sent ({self.packets.getTxRxResult(result)})")

    def _check_usable(self) -> None:
        if self.faulted is not None:
            raise DynamixelError(f"the arm is stopped after a fault: {self.faulted}")


USB_SERIAL_DEVICES = Path("/sys/bus/usb-serial/devices")
WANTED_LATENCY_MS = 1  # the FTDI adapter's default is 16 ms, and each bus transaction waits on it


def latency_timer(port: str) -> int | None:
    """The USB-serial adapter's latency timer (ms) behind `port` (a /dev/serial/by-id link is
    followed), or None when the port has none (not a USB-serial adapter, or no sysfs)."""
    name = Path(os.path.realpath(port)).name
    try:
        return int((USB_SERIAL_DEVICES / name / "latency_timer").read_text().strip())
    except (OSError, ValueError):
        return None


def latency_advice(port: str) -> str | None:
    """What to do about a latency timer above WANTED_LATENCY_MS, or None when there is nothing to do."""
    timer = latency_timer(port)
    if timer is None or timer <= WANTED_LATENCY_MS:
        return None
    name = Path(os.path.realpath(port)).name
    return (f"the USB adapter's latency timer on {port} is {timer} ms: every bus read waits on it; set it to "
            f"{WANTED_LATENCY_MS} ms with `echo {WANTED_LATENCY_MS} | sudo tee {USB_SERIAL_DEVICES / name / 'latency_timer'}` "
            f"(or a udev rule, docs/rig.md)")


def survey(port: str, baudrate: int = table.BAUDRATE) -> tuple[list[ServoInfo], list[int]]:
    """What answers on the bus: (servo details, missing IDs). Touches nothing but reads."""
    from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

    lock = PortLock(port)
    handler, packets = PortHandler(port), PacketHandler(2.0)
    try:
        if not (handler.openPort() and handler.setBaudRate(baudrate)):
            raise DynamixelError(f"cannot open the Dynamixel bus on {port}")
    except DynamixelError:
        lock.release()
        raise
    except Exception as error:
        lock.release()
        raise DynamixelError(f"cannot open the Dynamixel bus on {port} ({error})") from None
    found, missing = [], []
    try:
        for servo_id in ALL_IDS:
            model, result, _ = packets.ping(handler, servo_id)
            if result != COMM_SUCCESS:
                missing.append(servo_id)
                continue

            def read(address, size):
                reader = {1: packets.read1ByteTxRx, 2: packets.read2ByteTxRx}[size]
                return reader(handler, servo_id, address)[0]
            found.append(ServoInfo(servo_id, model, read(table.FIRMWARE_VERSION, 1),
                                   read(table.PRESENT_VOLTAGE, 2) / 10.0, read(table.PRESENT_TEMPERATURE, 1),
                                   error_bits(read(table.HARDWARE_ERROR, 1)), bool(read(table.TORQUE_ENABLE, 1))))
    finally:
        handler.closePort()
        lock.release()
    return found, missing
