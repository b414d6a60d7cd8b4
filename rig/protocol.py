"""Dynamixel Protocol 2.0 framing (shared/FACTS.md §2), for the bus emulator; the driver itself
speaks through ROBOTIS's dynamixel-sdk.

Packet: FF FF FD 00 | ID | LEN_L LEN_H | INST | params | CRC_L CRC_H, LEN = params + 3 (a status
packet's error byte counts as a parameter); FD is inserted after any FF FF FD in the payload;
CRC-16 (polynomial 0x8005, initial 0, no reflection) over the stuffed packet before the CRC.
"""

from __future__ import annotations

from dataclasses import dataclass

HEADER = bytes([0xFF, 0xFF, 0xFD, 0x00])

PING, READ, WRITE, REBOOT, STATUS, SYNC_READ, SYNC_WRITE = 0x01, 0x02, 0x03, 0x08, 0x55, 0x82, 0x83
# status error byte: bit 7 = a hardware error is pending; low bits: the instruction's error
ALERT = 0x80
ERROR_INSTRUCTION, ERROR_CRC, ERROR_DATA_RANGE, ERROR_ACCESS = 0x02, 0x03, 0x04, 0x07


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
        table.append(crc & 0xFFFF)
    return table


_TABLE = _crc_table()


def crc16(data: bytes) -> int:
    crc = 0
    for byte in data:
        crc = ((crc << 8) ^ _TABLE[((crc >> 8) ^ byte) & 0xFF]) & 0xFFFF
    return crc


def stuff(payload: bytes) -> bytes:
    out = bytearray()
    for byte in payload:
        out.append(byte)
        if out[-3:] == b"\xff\xff\xfd":
            out.append(0xFD)
    return bytes(out)


def unstuff(payload: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(payload):
        out.append(payload[i])
        if out[-3:] == b"\xff\xff\xfd" and i + 1 < len(payload) and payload[i + 1] == 0xFD:
            i += 1  # drop the stuffing byte
        i += 1
    return bytes(out)


def packet(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    body = stuff(bytes([instruction]) + params)
    length = len(body) + 2
    frame = HEADER + bytes([servo_id, length & 0xFF, length >> 8]) + body
    crc = crc16(frame)
    return frame + bytes([crc & 0xFF, crc >> 8])


def status(servo_id: int, error: int, params: bytes = b"") -> bytes:
    return packet(servo_id, STATUS, bytes([error]) + params)


@dataclass(frozen=True)
class Packet:
    servo_id: int
    instruction: int
    params: bytes


class Parser:
    """Reassembles packets from a byte stream; a frame with a bad CRC is dropped and counted."""

    def __init__(self):
        self.buffer = bytearray()
        self.bad_crc = 0

    def feed(self, data: bytes) -> list[Packet]:
        self.buffer += data
        found = []
        while True:
            start = self.buffer.find(HEADER)
            if start < 0:
                del self.buffer[:-3]
                return found
            del self.buffer[:start]
            if len(self.buffer) < 7:
                return found
            length = self.buffer[5] | self.buffer[6] << 8
            end = 7 + length
            if len(self.buffer) < end:
                return found
            frame = bytes(self.buffer[:end])
            del self.buffer[:end]
            if crc16(frame[:-2]) != (frame[-2] | frame[-1] << 8):
                self.bad_crc += 1
                continue
            body = unstuff(frame[7:-2])
            found.append(Packet(frame[4], body[0], body[1:]))
