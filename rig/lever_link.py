"""The lever potentiometer link: MCP3001 on the Raspberry Pi -> UDP -> the host.

The ADC (MCP3001 datasheet, §6.1, 8-bit SPI segments): with 16 clocks the two bytes read
    byte 0:  ?  ?  0  B9 B8 B7 B6 B5     (two bits while the input is sampled, then the null bit)
    byte 1:  B4 B3 B2 B1 B0 B1 B2 B3     (the last three are the LSB-first repeat)
so raw = (byte0 & 0x1F) << 5 | byte1 >> 3; the null bit must be 0 and the repeat must match, which
catches a garbled transfer. (The thesis's listing shifted the bytes differently.)

The datagram (network order) replaces the thesis's bare float:
    magic | session u32 | sequence u32 | sender time f64 | angle f64 | raw u16 | tag
With a shared key (`mimir lever-sensor keygen`, the file copied to the Pi) the magic is b"MLV2" and
the tag HMAC-SHA256 of everything before it (58 bytes in all): nobody without the key can make a
datagram the receiver believes, session and sequence included. Without a key (loopback, or
`insecure`) it is b"MLV1" with a CRC-32 (30 bytes), which catches corruption only. The session is
drawn at random when a sender starts; within a session the sequence only rises, so a replayed or
reordered datagram is told from a fresh one; a session the receiver has heard before and left is
never taken again.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import math
import os
import random
import socket
import struct
import threading
import time
import zlib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models import LeverReading, LeverSource
from models.errors import DeviceFault, InvalidValue
from models.lever import ADC_BITS, LEVER_RANGE, Calibration

PORT = 20000
RATE = 10.0  # Hz
STALE_AFTER = 0.5  # s without a valid reading
SPI_MODE, SPI_SPEED = 3, 2_800_000
RANGE_TOLERANCE = 0.1  # rad past the hinge's range still believed (calibration slack)

MAGIC, KEYED_MAGIC = b"MLV1", b"MLV2"
_BODY = struct.Struct("!4sIIddH")
DATAGRAM_SIZE = _BODY.size + 4  # with a CRC-32
KEYED_DATAGRAM_SIZE = _BODY.size + hashlib.sha256().digest_size  # with an HMAC-SHA256 tag
KEY_BYTES = 32
MAX_RATE = 1000.0  # Hz: the ADC and the link do not go faster
SESSIONS_REMEMBERED = 256  # sessions heard and left, never taken again


def make_key() -> bytes:
    return os.urandom(KEY_BYTES)


def write_key(path: Path) -> Path:
    """A new shared key in `path` (hex, readable by its owner only)."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        os.fchmod(descriptor, 0o600)  # a file replaced (--force) keeps its mode otherwise
    except OSError as error:
        raise InvalidValue(f"cannot write the key file {path} ({error.strerror}); give another path") from None
    with os.fdopen(descriptor, "w") as file:
        file.write(make_key().hex() + "\n")
    return path


def load_key(key: bytes | str | Path | None) -> bytes | None:
    """The shared key from bytes or a key file's path (hex, as `write_key` writes it)."""
    if key is None or isinstance(key, bytes):
        if key is not None and len(key) < 16:
            raise InvalidValue(f"a lever link key needs at least 16 bytes, got {len(key)}")
        return key
    try:
        text = Path(key).read_bytes().decode("ascii").strip()
    except UnicodeDecodeError:
        text = ""  # not text at all: reported below as not a key
    except (OSError, ValueError) as error:  # ValueError: a path no file can have (a null byte)
        why = error.strerror if isinstance(error, OSError) else "not a file name"
        # what was given is not echoed: it may be the secret itself, typed where its file's path goes
        raise InvalidValue(f"cannot read the lever link key file given ({why}); give the path of a key file "
                           f"made with `mimir lever-sensor keygen --out FILE`, not the key itself") from None
    try:
        secret = load_key(bytes.fromhex(text))
    except ValueError:
        raise InvalidValue(f"{key} is not a lever link key (hex); make one with `mimir lever-sensor keygen`") from None
    if not any(secret):
        raise InvalidValue(f"the key in {key} is all zeros; make a new one with `mimir lever-sensor keygen --force`")
    mode = Path(key).stat().st_mode & 0o777
    if mode & 0o077:
        raise InvalidValue(f"the key file {key} may be read by other users (mode {mode:o}); make it its owner's "
                           f"only: chmod 600 {key}")
    return secret


def allowed_addresses(senders: list[str] | None) -> set[str] | None:
    """The IPv4 addresses the lever sensor may send from, each name resolved (None: any sender)."""
    if senders is None:
        return None
    addresses = set()
    for sender in senders:
        try:
            addresses.add(socket.gethostbyname(sender))
        except (OSError, UnicodeError):
            raise InvalidValue(f"lever sensor address {sender!r} is neither an IPv4 address nor a name this machine "
                               f"resolves; give the Raspberry Pi's address, e.g. 192.168.1.20") from None
    return addresses


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


def require_key_off_loopback(host: str, key: bytes | None, insecure: bool, what: str) -> None:
    if key is None and not insecure and not is_loopback(host):
        raise InvalidValue(f"the lever link {what} {host} is off this machine and has no key: give --key FILE "
                           f"(made by `mimir lever-sensor keygen`), or --insecure to accept unauthenticated readings")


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


def _tag(key: bytes, body: bytes) -> bytes:
    return hmac.new(key, body, hashlib.sha256).digest()


def encode_datagram(reading: Datagram, key: bytes | None = None) -> bytes:
    body = _BODY.pack(KEYED_MAGIC if key else MAGIC, reading.session, reading.sequence, reading.sent_at,
                      reading.angle, reading.raw)
    return body + (_tag(key, body) if key else struct.pack("!I", zlib.crc32(body)))


def decode_datagram(data: bytes, key: bytes | None = None) -> Datagram:
    """The datagram's fields, or ValueError naming what is wrong with it (its first word is the reason)."""
    size = KEYED_DATAGRAM_SIZE if key else DATAGRAM_SIZE
    if len(data) != size:
        raise InvalidValue(f"size: {len(data)} bytes, not {size}")
    body = data[:_BODY.size]
    if key:
        if not hmac.compare_digest(_tag(key, body), data[_BODY.size:]):
            raise InvalidValue("tag: not signed with this link's key")
    elif zlib.crc32(body) != struct.unpack("!I", data[-4:])[0]:
        raise InvalidValue("crc: the checksum does not match")
    magic, session, sequence, sent_at, angle, raw = _BODY.unpack(body)
    if magic != (KEYED_MAGIC if key else MAGIC):
        raise InvalidValue(f"magic: {magic!r} is not {KEYED_MAGIC if key else MAGIC!r}")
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
                 rate: float = RATE, key: bytes | str | Path | None = None, insecure: bool = False):
        self.key = self.check(target, rate, key, insecure)
        self.adc, self.target, self.rate = adc, target, float(rate)
        self.calibration = calibration or Calibration()
        self.session = random.getrandbits(32)
        self.sequence = 0
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    @staticmethod
    def check(target: tuple[str, int], rate: float, key=None, insecure: bool = False) -> bytes | None:
        """What a sender to `target` would refuse, refused before anything is opened; its key."""
        if not (isinstance(rate, (int, float)) and math.isfinite(rate) and 0 < rate <= MAX_RATE):
            raise InvalidValue(f"the lever sender's rate must be in (0, {MAX_RATE:g}] readings a second, got {rate}")
        key = load_key(key)
        require_key_off_loopback(target[0], key, insecure, "receiver")
        return key

    def send_once(self) -> Datagram:
        raw = self.adc.read_raw()
        self.sequence += 1
        reading = Datagram(self.session, self.sequence, time.time(), self.calibration.to_angle(raw), raw)
        self.socket.sendto(encode_datagram(reading, self.key), self.target)
        return reading

    def run(self, stop: threading.Event, errors: Counter | None = None) -> None:
        period = 1.0 / self.rate
        next_time = time.monotonic()
        errors = Counter() if errors is None else errors
        while not stop.is_set():
            try:
                self.send_once()
            except ValueError:  # a garbled ADC transfer: skip this reading, never send a bad one
                errors["adc"] += 1
            except OSError:  # the network is down for a moment (no route, no buffer): try the next one
                errors["network"] += 1
            next_time += period
            stop.wait(max(0.0, next_time - time.monotonic()))

    def close(self) -> None:
        self.socket.close()


class LeverReceiver:
    """The host side: validates every datagram and keeps the latest good reading."""

    def __init__(self, bind: tuple[str, int] = ("0.0.0.0", PORT), allowed_senders: list[str] | None = None,
                 stale_after: float = STALE_AFTER, clock=time.monotonic, key: bytes | str | Path | None = None,
                 insecure: bool = False):
        if not (isinstance(stale_after, (int, float)) and math.isfinite(stale_after) and stale_after > 0):
            raise InvalidValue(f"stale_after must be a finite number of seconds > 0, got {stale_after}")
        self.key = self.check(bind[0], allowed_senders, key, insecure)
        self.allowed = allowed_addresses(allowed_senders)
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
        self._left: list[int] = []  # sessions heard before the present one
        self._counts: Counter = Counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._listen, name="lever-receiver", daemon=True)
        self._thread.start()

    @staticmethod
    def check(host: str, allowed_senders=None, key=None, insecure: bool = False) -> bytes | None:
        """What a receiver on `host` would refuse, refused before anything is opened; its key."""
        if allowed_senders is not None and (isinstance(allowed_senders, (str, bytes)) or
                                            not all(isinstance(a, str) for a in allowed_senders)):
            raise InvalidValue(f"allowed_senders must be a list of addresses, got {allowed_senders!r}")
        allowed_addresses(allowed_senders)  # a name that does not resolve is refused here, not every datagram after
        key = load_key(key)
        require_key_off_loopback(host, key, insecure, "listening address")
        return key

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
            reading = decode_datagram(data, self.key)
        except ValueError as error:
            return str(error).split(":", 1)[0]
        now = self.clock()
        if self.key is not None and reading.session in self._left:
            return "replayed_or_reordered"  # an old session's datagrams, played again
        if self._last is not None:
            session, sequence = self._last
            fresh = now - self._received_at <= self.stale_after
            if reading.session == session and reading.sequence <= sequence:
                return "replayed_or_reordered"
            elif reading.session != session and fresh:
                return "other_session"  # a second sender, or a replay, while the first still speaks
            elif reading.session != session:  # the first went quiet: a restarted sender takes over
                self._left = [*self._left, session][-SESSIONS_REMEMBERED:]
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
