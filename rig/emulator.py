"""A Dynamixel bus on a pseudo-terminal: XM430-W350 servos with their control tables, speaking
Protocol 2.0, so tests run the real dynamixel-sdk and the driver against it.

Motion follows the time-based profile (Drive Mode bit 2: Profile Velocity is the move time and
Profile Acceleration the ramp, in ms). Faults can be injected per servo: no reply, a late reply, a corrupt CRC,
a hardware error bit; and the whole port can be closed (a pulled USB cable).
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty

from models.profile import trapezoid_share
from rig import protocol as p
from rig.control_table import (
    BAUD_RATE,
    CURRENT_LIMIT,
    DRIVE_MODE,
    EEPROM_END,
    FIRMWARE,
    FIRMWARE_VERSION,
    GOAL_POSITION,
    HARDWARE_ERROR,
    ID,
    MAX_POSITION,
    MODEL_NUMBER,
    MODEL_XM430_W350,
    MOVING,
    OPERATING_MODE,
    PRESENT_CURRENT,
    PRESENT_POSITION,
    PRESENT_TEMPERATURE,
    PRESENT_VELOCITY,
    PRESENT_VOLTAGE,
    PROFILE_ACCELERATION,
    PROFILE_VELOCITY,
    RETURN_DELAY,
    TABLE_SIZE,
    TIME_BASED_PROFILE,
    TORQUE_ENABLE,
    VELOCITY_LIMIT,
)

XM430_CURRENT_LIMIT = 1193  # units of 2.69 mA (3.2 A): the XM430-W350's factory Current Limit


class Servo:
    def __init__(self, servo_id: int, position: int = 2048):
        self.table = bytearray(TABLE_SIZE)
        self._put(MODEL_NUMBER, 2, MODEL_XM430_W350)
        self._put(FIRMWARE_VERSION, 1, FIRMWARE)
        self._put(ID, 1, servo_id)
        self._put(BAUD_RATE, 1, 3)
        self._put(RETURN_DELAY, 1, 250)
        self._put(OPERATING_MODE, 1, 3)
        self._put(VELOCITY_LIMIT, 4, 200)
        self._put(MAX_POSITION, 4, 4095)
        self._put(PRESENT_POSITION, 4, position)
        self._put(GOAL_POSITION, 4, position)
        self._put(PRESENT_VOLTAGE, 2, 120)
        self._put(PRESENT_TEMPERATURE, 1, 34)
        self._put(CURRENT_LIMIT, 2, XM430_CURRENT_LIMIT)
        self.silent = False  # fault: no reply at all
        self.blocked = False  # fault: something holds the joint where it is; it strains at its current limit
        self.corrupt = False  # fault: replies with a bad CRC
        self.late = 0  # fault: this many next replies come `late_by` s late (past the driver's timeout)
        self.late_by = 0.08
        self._move: tuple[float, int, int, float, float] | None = None  # t0, start, goal, total s, ramp s

    @property
    def servo_id(self) -> int:
        return self.table[ID]

    def _put(self, address: int, size: int, value: int) -> None:
        self.table[address:address + size] = (value & ((1 << 8 * size) - 1)).to_bytes(size, "little")

    def get(self, address: int, size: int, signed: bool = False) -> int:
        return int.from_bytes(self.table[address:address + size], "little", signed=signed)

    def set_hardware_error(self, bits: int) -> None:
        """Raise hardware error bits (FACTS §2: 0 voltage, 2 overheating, 3 encoder, 4 shock, 5 overload);
        the servo then drops torque, as the real one does, until it is rebooted."""
        self._put(HARDWARE_ERROR, 1, bits)
        self._put(TORQUE_ENABLE, 1, 0)
        self._move = None

    # --- instructions -------------------------------------------------------------------------
    def read(self, address: int, length: int) -> tuple[int, bytes]:
        self.update()
        if address + length > TABLE_SIZE:
            return p.ERROR_DATA_RANGE, b""
        return self.alert(), bytes(self.table[address:address + length])

    def write(self, address: int, data: bytes) -> int:
        if address + len(data) > TABLE_SIZE:
            return p.ERROR_DATA_RANGE
        if address < EEPROM_END and self.get(TORQUE_ENABLE, 1):
            return p.ERROR_ACCESS  # EEPROM is writable only with torque off
        if self.get(HARDWARE_ERROR, 1) and address <= TORQUE_ENABLE < address + len(data) \
                and data[TORQUE_ENABLE - address]:
            return p.ERROR_ACCESS | self.alert()  # no torque until rebooted
        self.update()
        self.table[address:address + len(data)] = data
        if address <= GOAL_POSITION < address + len(data) and self.get(TORQUE_ENABLE, 1):
            self._start_move()
        return self.alert()

    def reboot(self) -> None:
        self._put(HARDWARE_ERROR, 1, 0)
        self._put(TORQUE_ENABLE, 1, 0)
        self._move = None

    def alert(self) -> int:
        return p.ALERT if self.get(HARDWARE_ERROR, 1) else 0

    # --- motion ---------------------------------------------------------------------------------
    def _start_move(self) -> None:
        start, goal = self.get(PRESENT_POSITION, 4, signed=True), self.get(GOAL_POSITION, 4, signed=True)
        if self.get(DRIVE_MODE, 1) & TIME_BASED_PROFILE:
            total = self.get(PROFILE_VELOCITY, 4) / 1000.0
            ramp = min(self.get(PROFILE_ACCELERATION, 4) / 1000.0, total / 2)
        else:
            total, ramp = 0.0, 0.0
        self._move = (time.monotonic(), start, goal, total, ramp)

    def update(self) -> None:
        if self.blocked:
            straining = self._move is not None or self.get(GOAL_POSITION, 4, signed=True) != \
                self.get(PRESENT_POSITION, 4, signed=True)
            self._put(PRESENT_CURRENT, 2, self.get(CURRENT_LIMIT, 2) if straining else 0)
            self._put(PRESENT_VELOCITY, 4, 0)
            return
        if self._move is None:
            return
        began, start, goal, total, ramp = self._move
        elapsed = time.monotonic() - began
        share = 1.0 if total <= 0 else trapezoid_share(elapsed / total, ramp / total)
        position = round(start + (goal - start) * share)
        previous = self.get(PRESENT_POSITION, 4, signed=True)
        self._put(PRESENT_POSITION, 4, position)
        self._put(PRESENT_VELOCITY, 4, 0 if share >= 1.0 else round((position - previous) * 0.5))
        self._put(MOVING, 1, 0 if share >= 1.0 else 1)
        if share >= 1.0:
            self._move = None


class BusEmulator:
    """Servos behind a pseudo-terminal; `port` is the device path to give the driver."""

    def __init__(self, servos: list[Servo], adapter_latency: float = 0.0):
        """`adapter_latency` (s): a USB adapter's latency timer, which holds what the servos answer
        this long before the host gets it (an FTDI adapter's default is 16 ms)."""
        self.servos = {servo.servo_id: servo for servo in servos}
        self.adapter_latency = adapter_latency
        self._held = bytearray()  # replies the adapter holds until its timer runs out
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._parser = p.Parser()
        self._stop = threading.Event()
        self.packets = 0
        self._thread = threading.Thread(target=self._serve, name="dynamixel-bus", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.05)
                if not ready:
                    continue
                data = os.read(self._master, 4096)
            except OSError:
                return
            for packet in self._parser.feed(data):
                self.packets += 1
                self._answer(packet)
            if self._held:
                time.sleep(self.adapter_latency)
                held, self._held = bytes(self._held), bytearray()
                self._send(held)

    def _reply(self, servo: Servo, error: int, params: bytes = b"") -> None:
        if servo.silent:
            return
        frame = bytearray(p.status(servo.servo_id, error, params))
        if servo.corrupt:
            frame[-1] ^= 0xFF
        if servo.late:
            servo.late -= 1
            threading.Timer(servo.late_by, self._send, (bytes(frame),)).start()
        else:
            self._write(bytes(frame))

    def _write(self, frame: bytes) -> None:
        if self.adapter_latency:
            self._held += frame
        else:
            self._send(frame)

    def _send(self, frame: bytes) -> None:
        try:
            os.write(self._master, frame)
        except OSError:
            pass  # unplugged meanwhile

    def _answer(self, packet: p.Packet) -> None:
        if packet.instruction == p.SYNC_WRITE:
            address, length = _word(packet.params, 0), _word(packet.params, 2)
            block = packet.params[4:]
            for i in range(0, len(block) - length, length + 1):
                servo = self.servos.get(block[i])
                if servo is not None:
                    servo.write(address, block[i + 1:i + 1 + length])
            return
        if packet.instruction == p.SYNC_READ:
            address, length = _word(packet.params, 0), _word(packet.params, 2)
            for servo_id in packet.params[4:]:
                servo = self.servos.get(servo_id)
                if servo is not None:
                    error, data = servo.read(address, length)
                    self._reply(servo, error, data)
            return
        servo = self.servos.get(packet.servo_id)
        if servo is None:
            return
        if packet.instruction == p.PING:
            self._reply(servo, servo.alert(), bytes(servo.table[MODEL_NUMBER:MODEL_NUMBER + 2]) + bytes([FIRMWARE]))
        elif packet.instruction == p.READ:
            error, data = servo.read(_word(packet.params, 0), _word(packet.params, 2))
            self._reply(servo, error, data)
        elif packet.instruction == p.WRITE:
            self._reply(servo, servo.write(_word(packet.params, 0), packet.params[2:]))
        elif packet.instruction == p.REBOOT:
            servo.reboot()
            self._reply(servo, 0)
        else:
            self._reply(servo, p.ERROR_INSTRUCTION)

    def unplug(self) -> None:
        """The USB cable pulled: the bus stops answering and the device goes away."""
        self._stop.set()
        self._thread.join(timeout=1.0)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def close(self) -> None:
        self.unplug()


def _word(data: bytes, at: int) -> int:
    return data[at] | data[at + 1] << 8
