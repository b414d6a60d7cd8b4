"""The lever potentiometer link: MCP3001 on the Raspberry Pi -> UDP -> the host.

The ADC (MCP3001 datasheet, §6.1, 8-bit SPI segments): with 16 clocks the two bytes read
    byte 0:  ?  ?  0  B9 B8 B7 B6 B5     (two bits while the input is sampled, then the null bit)
    byte 1:  B4 B3 B2 B1 B0 B1 B2 B3     (the last three are the LSB-first repeat)
so raw = (byte0 & 0x1F) << 5 | byte1 >> 3; the null bit must be 0 and the repeat must match, which
catches a garbled transfer. (The thesis's listing shifted the bytes differently.)

The datagram (30 bytes, network order) replaces the thesis's bare float:
    magic b"MLV1" | session u32 | sequence u32 | sender time f64 | angle f64 | raw u16 | CRC-32 u32
The session is drawn at random when a sender starts; within a session the sequence only rises, so
a replayed or reordered datagram is told from a fresh one.
"""

from __future__ import annotations

import math
import random
import socket
import struct
import threading
import time
import zlib
from collections import Counter
from dataclasses import dataclass

import numpy as np

from models import LeverReading, LeverSource
from models.errors import DeviceFault, InvalidValue
from models.lever import ADC_BITS, LEVER_RANGE, Calibration

PORT = 20000
RATE = 10.0  # Hz
STALE_AFTER = 0.5  # s without a valid reading
SPI_MODE, SPI_SPEED = 3, 2_800_000
RANGE_TOLERANCE = 0.1  # rad past the hinge's range still believed (calibration slack)

MAGIC = b"MLV1"
_BODY = struct.Struct("!4sIIddH")
DATAGRAM_SIZE = _BODY.size + 4


def decode_mcp3001(data: bytes | list[int]) -> int:
    """The 10-bit count from the two bytes of one MCP3001 transfer."""
    if len(data) != 2:
        raise InvalidValue(f"an MCP3001 transfer is 2 bytes, got {len(data)}")
    high, low = data
    if high & 0x20:
        raise InvalidValue(f"MCP3001 null bit is set (bytes {high:#04x} {low:#04x}): check the wiring and SPI mode")
    raw = (high & 0x1F) << 5 | low >> 3
    repeat = (low >> 2 & 1) | (low >> 1 & 1) << 1 | (low & 1) << 2  # B1 B2 B3, least significant first
    if repeat != (raw >> 1) & 0b111:
        raise InvalidValue(f"MCP3001 transfer garbled: LSB-first repeat {repeat:03b} does not match {raw:#x}")
    return raw


def encode_mcp3001(raw: int) -> bytes:
    """What the ADC puts on the wire for `raw` (the two unknown bits read as 1): for fake devices."""
    if not 0 <= raw < 2 ** ADC_BITS:
        raise InvalidValue(f"raw count {raw} is outside 10 bits")
    b1, b2, b3 = raw >> 1 & 1, raw >> 2 & 1, raw >> 3 & 1
    return bytes([0xC0 | raw >> 5, (raw & 0x1F) << 3 | b1 << 2 | b2 << 1 | b3])


class Mcp3001:
    """The ADC behind an spidev-like object (`xfer2(list) -> list`)."""

    def __init__(self, spi):
        self.spi = spi

    def read_raw(self) -> int:
        return decode_mcp3001(bytes(self.spi.xfer2([0, 0])))


def open_spi(bus: int = 0, device: int = 0):
    """The Raspberry Pi's SPI device, configured for the MCP3001 (mode 3, 2.8 MHz)."""
    try:
        import spidev
    except ImportError:
        raise DeviceFault("the lever sensor needs the spidev package on the Raspberry Pi: pip install spidev") from None
    spi = spidev.SpiDev()
    try:
        spi.open(bus, device)
    except OSError as error:
        raise DeviceFault(f"cannot open /dev/spidev{bus}.{device} ({error}); enable SPI with raspi-config") from None
    spi.mode, spi.max_speed_hz = SPI_MODE, SPI_SPEED
    return spi


@dataclass(frozen=True)
class Datagram:
    session: int
    sequence: int
    sent_at: float  # s, the sender's clock (for logs; the receiver timestamps with its own)
    angle: float  # rad
    raw: int


def encode_datagram(reading: Datagram) -> bytes:
    body = _BODY.pack(MAGIC, reading.session, reading.sequence, reading.sent_at, reading.angle, reading.raw)
    return body + struct.pack("!I", zlib.crc32(body))


def decode_datagram(data: bytes) -> Datagram:
    """The datagram's fields, or ValueError naming what is wrong with it (its first word is the reason)."""
    if len(data) != DATAGRAM_SIZE:
        raise InvalidValue(f"size: {len(data)} bytes, not {DATAGRAM_SIZE}")
    body, (crc,) = data[:-4], struct.unpack("!I", data[-4:])
    if zlib.crc32(body) != crc:
        raise InvalidValue("crc: the checksum does not match")
    magic, session, sequence, sent_at, angle, raw = _BODY.unpack(body)
    if magic != MAGIC:
        raise InvalidValue(f"magic: {magic!r} is not {MAGIC!r}")
    if not (math.isfinite(angle) and math.isfinite(sent_at)):
        raise InvalidValue("value: the angle or the time is not a finite number")
    if abs(angle) > LEVER_RANGE + RANGE_TOLERANCE:
        raise InvalidValue(f"range: {angle} rad is outside the lever's range")
    if raw >= 2 ** ADC_BITS:
        raise InvalidValue(f"range: raw count {raw} is outside 10 bits")
    return Datagram(session, sequence, sent_at, angle, raw)


class LeverSender:
    """Reads the ADC and sends the angle at `rate` Hz (the Raspberry Pi side)."""

    def __init__(self, adc: Mcp3001, target: tuple[str, int], calibration: Calibration | None = None,
                 rate: float = RATE):
        self.adc, self.target, self.rate = adc, target, rate
        self.calibration = calibration or Calibration()
        self.session = random.getrandbits(32)
        self.sequence = 0
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send_once(self) -> Datagram:
        raw = self.adc.read_raw()
        self.sequence += 1
        reading = Datagram(self.session, self.sequence, time.time(), self.calibration.to_angle(raw), raw)
        self.socket.sendto(encode_datagram(reading), self.target)
        return reading

    def run(self, stop: threading.Event, errors: Counter | None = None) -> None:
        period = 1.0 / self.rate
        next_time = time.monotonic()
        while not stop.is_set():
            try:
                self.send_once()
            except ValueError:  # a garbled ADC transfer: skip this reading, never send a bad one
                if errors is not None:
                    errors["adc"] += 1
            next_time += period
            stop.wait(max(0.0, next_time - time.monotonic()))

    def close(self) -> None:
        self.socket.close()


class LeverReceiver:
    """The host side: validates every datagram and keeps the latest good reading."""

    def __init__(self, bind: tuple[str, int] = ("0.0.0.0", PORT), allowed_senders: list[str] | None = None,
                 stale_after: float = STALE_AFTER, clock=time.monotonic):
        self.allowed = None if allowed_senders is None else set(allowed_senders)
        self.stale_after, self.clock = stale_after, clock
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.socket.bind(bind)
        except OSError as error:
            self.socket.close()
            raise DeviceFault(f"cannot listen for the lever sensor on {bind[0]}:{bind[1]} ({error}); "
                               f"is another listener running?") from None
        self.socket.settimeout(0.1)
        self.address = self.socket.getsockname()
        self._lock = threading.Lock()
        self._latest: LeverReading | None = None
        self._received_at = -math.inf
        self._last: tuple[int, int] | None = None  # (session, sequence) accepted last
        self._counts: Counter = Counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._listen, name="lever-receiver", daemon=True)
        self._thread.start()

    def _listen(self) -> None:
        while not self._stop.is_set():
            try:
                data, (host, _port) = self.socket.recvfrom(2048)
            except socket.timeout:
                continue
            except OSError:
                break
            self.handle(data, host)

    def handle(self, data: bytes, sender: str) -> bool:
        """Check one datagram; True if it became the latest reading."""
        with self._lock:
            reason = self._reject_reason(data, sender)
            if reason is not None:
                self._counts[f"rejected_{reason}"] += 1
                return False
            self._counts["accepted"] += 1
            return True

    def _reject_reason(self, data: bytes, sender: str) -> str | None:
        if self.allowed is not None and sender not in self.allowed:
            return "sender"
        try:
            reading = decode_datagram(data)
        except ValueError as error:
            return str(error).split(":", 1)[0]
        now = self.clock()
        if self._last is not None:
            session, sequence = self._last
            fresh = now - self._received_at <= self.stale_after
            if reading.session == session and reading.sequence <= sequence:
                return "replayed_or_reordered"
            if reading.session != session and fresh:
                return "other_session"  # a second sender, or a replay, while the first still speaks
        self._last = (reading.session, reading.sequence)
        self._received_at = now
        self._latest = LeverReading(angle=reading.angle, position=np.full(3, np.nan),
                                    source=LeverSource.MEASURED, timestamp=now)
        return None

    def latest(self) -> LeverReading | None:
        """The newest valid reading, or None when there is none or it is older than `stale_after`."""
        with self._lock:
            if self._latest is None or self.clock() - self._received_at > self.stale_after:
                return None
            return self._latest

    def stats(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.socket.close()
