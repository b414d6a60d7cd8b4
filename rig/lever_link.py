"""The lever potentiometer link: MCP3001 on the Raspberry Pi -> UDP -> the host.

The ADC (MCP3001 datasheet, §6.1, 8-bit SPI segments): with 16 clocks the two bytes read
    byte 0:  ?  ?  0  B9 B8 B7 B6 B5     (two bits while the input is sampled, then the null bit)
    byte 1:  B4 B3 B2 B1 B0 B1 B2 B3     (the last three are the LSB-first repeat)
so raw = (byte0 & 0x1F) << 5 | byte1 >> 3; the null bit must be 0 and the repeat must match, which
catches a garbled transfer. (The thesis's listing shifted the bytes differently.)

The reading (network order) replaces the thesis's bare float:
    magic | session u32 | sequence u32 | epoch u64 | challenge 8 | sender time f64 | angle f64 | raw u16 | tag
With a shared key (`mimir lever-sensor keygen`, the file copied to the Pi) the magic is b"MLR2" and
the tag HMAC-SHA256 of everything before it (78 bytes in all): nobody without the key can make a
datagram the receiver believes. Without a key (loopback, or `insecure`) it is b"MLR1" with a CRC-32
(50 bytes), which catches corruption only. The session is drawn at random when a sender starts;
within a session the sequence rises (wrapping at 2^32), so a replayed or reordered datagram is told
from a fresh one. The challenge is the receiver's (see LeverReceiver): the receiver answers a reading
it cannot take, and one whose challenge is ageing, with
    magic | session u32 | epoch u64 | challenge 8 | refused u8 | tag
(b"MLC2" / b"MLC1"), sent back to the reading's source, and the sender's next readings carry it.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import math
import multiprocessing
import os
import secrets
import select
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

MAGIC, KEYED_MAGIC = b"MLR1", b"MLR2"  # a reading: with a CRC-32 / an HMAC-SHA256 tag
CHALLENGE_MAGIC, KEYED_CHALLENGE_MAGIC = b"MLC1", b"MLC2"
_READING = struct.Struct("!4sIIQ8sddH")
_CHALLENGE = struct.Struct("!4sIQ8sB")
_EPOCH = struct.Struct("!IQ")
TAG_BYTES = hashlib.sha256().digest_size
DATAGRAM_SIZE = _READING.size + 4
KEYED_DATAGRAM_SIZE = _READING.size + TAG_BYTES
CHALLENGE_BYTES = 8
CHALLENGE_PERIOD = 0.2  # s: a reading is taken within 2 periods of its challenge (under STALE_AFTER)
SEQUENCE_SPAN = 2 ** 32
KEY_BYTES = 32
MAX_RATE = 1000.0  # Hz: the ADC and the link do not go faster
# a flood is dropped cheaply, by size and magic; then a source other than the live sensor whose
# datagrams fail after hashing spends its budget (FAILURES a second, FAILURE_BURST at once), and all
# such sources together at most ALL_FAILURES a second: past them its datagrams are not hashed
FAILURES, FAILURE_BURST, ALL_FAILURES, SOURCES_TRACKED = 20.0, 50.0, 500.0, 1024
REPLY_RATE = 200.0  # challenges sent a second to sources other than the live sensor, at most
RECEIVE_LIMIT = 2048  # bytes read of a datagram: anything longer is refused by size anyway
RECEIVE_BUFFER = 1 << 20  # bytes asked of the kernel (it caps them at net.core.rmem_max)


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


def host_and_port(text: str, default_host: str) -> tuple[str, int]:
    """HOST[:PORT] (PORT by default) as (host, port), the port checked."""
    host, _, port = text.rpartition(":") if ":" in text else (text, "", str(PORT))
    try:
        number = int(port)
    except ValueError:
        raise InvalidValue(f"{text!r} is not HOST[:PORT]") from None
    if not 0 <= number <= 65535:
        raise InvalidValue(f"port {number} in {text!r} is not a UDP port (0-65535)")
    return host or default_host, number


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
    """A reading as it travels: the sender's session and sequence, the receiver's challenge it answers."""

    session: int
    sequence: int
    epoch: int  # the receiver's challenge period the challenge was drawn for
    challenge: bytes  # CHALLENGE_BYTES the receiver sent this session (zeros: none yet)
    sent_at: float  # s, the sender's clock (for logs: freshness is the challenge's)
    angle: float  # rad
    raw: int


@dataclass(frozen=True)
class Challenge:
    """What the receiver answers a reading it cannot take yet, or one whose challenge is getting old."""

    session: int
    epoch: int
    challenge: bytes
    refused: bool  # the reading it answers was refused: the sender sends the next one at once


def _tag(key: bytes, body: bytes) -> bytes:
    return hmac.new(key, body, hashlib.sha256).digest()


def _seal(body: bytes, key: bytes | None) -> bytes:
    return body + (_tag(key, body) if key else struct.pack("!I", zlib.crc32(body)))


def _open(data: bytes, layout: struct.Struct, magics: tuple[bytes, bytes], key: bytes | None) -> tuple:
    """The fields of a sealed packet, or InvalidValue whose first word is what is wrong with it."""
    size = layout.size + (TAG_BYTES if key else 4)
    if len(data) != size:
        raise InvalidValue(f"size: {len(data)} bytes, not {size}")
    magic = magics[1] if key else magics[0]
    if data[:4] != magic:
        raise InvalidValue(f"magic: {data[:4]!r} is not {magic!r}")
    body = data[:layout.size]
    if key:
        if not hmac.compare_digest(_tag(key, body), data[layout.size:]):
            raise InvalidValue("tag: not signed with this link's key")
    elif zlib.crc32(body) != struct.unpack("!I", data[-4:])[0]:
        raise InvalidValue("crc: the checksum does not match")
    return layout.unpack(body)[1:]


def encode_datagram(reading: Datagram, key: bytes | None = None) -> bytes:
    return _seal(_READING.pack(KEYED_MAGIC if key else MAGIC, reading.session, reading.sequence, reading.epoch,
                               reading.challenge, reading.sent_at, reading.angle, reading.raw), key)


def decode_datagram(data: bytes, key: bytes | None = None) -> Datagram:
    """The datagram's fields, or ValueError naming what is wrong with it (its first word is the reason)."""
    reading = Datagram(*_open(data, _READING, (MAGIC, KEYED_MAGIC), key))
    if not (math.isfinite(reading.angle) and math.isfinite(reading.sent_at)):
        raise InvalidValue("value: the angle or the time is not a finite number")
    if abs(reading.angle) > LEVER_RANGE + RANGE_TOLERANCE:
        raise InvalidValue(f"range: {reading.angle} rad is outside the lever's range")
    if reading.raw >= 2 ** ADC_BITS:
        raise InvalidValue(f"range: raw count {reading.raw} is outside 10 bits")
    return reading


def encode_challenge(challenge: Challenge, key: bytes | None = None) -> bytes:
    return _seal(_CHALLENGE.pack(KEYED_CHALLENGE_MAGIC if key else CHALLENGE_MAGIC, challenge.session,
                                 challenge.epoch, challenge.challenge, challenge.refused), key)


def decode_challenge(data: bytes, key: bytes | None = None) -> Challenge:
    session, epoch, value, refused = _open(data, _CHALLENGE, (CHALLENGE_MAGIC, KEYED_CHALLENGE_MAGIC), key)
    return Challenge(session, epoch, value, bool(refused))


def is_newer(sequence: int, than: int) -> bool:
    """Serial-number order (RFC 1982) on 32 bits: the sequence wraps, and the one after 2^32-1 is 0."""
    return 0 < (sequence - than) % SEQUENCE_SPAN < SEQUENCE_SPAN // 2


class LeverSender:
    """Reads the ADC and sends the angle at `rate` Hz (the Raspberry Pi side), answering the
    receiver's challenges."""

    def __init__(self, adc: Mcp3001, target: tuple[str, int], calibration: Calibration | None = None,
                 rate: float = RATE, key: bytes | str | Path | None = None, insecure: bool = False):
        self.key = self.check(target, rate, key, insecure)
        self.adc, self.target, self.rate = adc, target, float(rate)
        self.calibration = calibration or Calibration()
        self.session = secrets.randbits(32)
        self.sequence = 0
        self.epoch, self.challenge = 0, bytes(CHALLENGE_BYTES)  # none yet: the first reading asks for one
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
        self.sequence = (self.sequence + 1) % SEQUENCE_SPAN
        reading = Datagram(self.session, self.sequence, self.epoch, self.challenge, time.time(),
                           self.calibration.to_angle(raw), raw)
        self.socket.sendto(encode_datagram(reading, self.key), self.target)
        return reading

    def take_challenges(self, timeout: float = 0.0) -> bool:
        """Take the challenges the receiver has sent this session (waiting up to `timeout` s for the
        first); True if one says a reading was refused."""
        refused = False
        while select.select([self.socket], [], [], timeout)[0]:
            timeout = 0.0
            try:
                data = self.socket.recv(RECEIVE_LIMIT)
                challenge = decode_challenge(data, self.key)
            except ConnectionRefusedError:  # no receiver listens yet (an earlier datagram's ICMP)
                continue
            except ValueError:
                continue  # not the receiver's, or not for this key
            if challenge.session == self.session:
                self.epoch, self.challenge = challenge.epoch, challenge.challenge
                refused |= challenge.refused
        return refused

    def run(self, stop: threading.Event, errors: Counter | None = None) -> None:
        period = 1.0 / self.rate
        next_time = time.monotonic()
        errors = Counter() if errors is None else errors
        while not stop.is_set():
            self._send_counted(errors)
            next_time += period
            answered = False
            while (remaining := next_time - time.monotonic()) > 0 and not stop.is_set():
                if self.take_challenges(min(remaining, 0.1)) and not answered:
                    answered = True  # the refused reading is sent again at once, once a period
                    self._send_counted(errors)

    def _send_counted(self, errors: Counter) -> None:
        try:
            self.send_once()
        except ValueError:  # a garbled ADC transfer: skip this reading, never send a bad one
            errors["adc"] += 1
        except OSError:  # the network is down for a moment (no route, no buffer): try the next one
            errors["network"] += 1

    def close(self) -> None:
        self.socket.close()


@dataclass
class _Live:
    """The session the receiver takes readings from."""

    session: int
    sequence: int
    received_at: float
    renewed: int  # the last epoch whose challenge was sent to it


class _Buckets:
    """A token bucket per key (`rate` a second, at most `burst`), for at most `size` keys at a time."""

    def __init__(self, rate: float, burst: float, size: int):
        self.rate, self.burst, self.size = rate, burst, size
        self._buckets: dict = {}

    def _tokens(self, key, now: float) -> float:
        tokens, then = self._buckets.get(key, (self.burst, now))
        return min(self.burst, tokens + max(0.0, now - then) * self.rate)

    def has(self, key, now: float) -> bool:
        return self._tokens(key, now) >= 1.0

    def spend(self, key, now: float) -> bool:
        """Take a token if there is one; whether there was."""
        tokens = self._tokens(key, now)
        self._buckets.pop(key, None)
        if len(self._buckets) >= self.size:
            del self._buckets[next(iter(self._buckets))]  # the key heard from least recently
        self._buckets[key] = (tokens - 1.0 if tokens >= 1.0 else tokens, now)
        return tokens >= 1.0


REASONS = ("size", "magic", "sender", "rate", "tag", "crc", "value", "range", "unchallenged",
           "replayed_or_reordered", "other_session")  # why a datagram is refused, cheapest check first
_HASHED = frozenset(REASONS[4:])  # refused after its tag was computed


class LinkGate:
    """The receiver's checks and its state, without a socket: `handle` takes one datagram and says
    whether it became the latest reading; `send(data, source)` carries the challenges back.

    Freshness is a challenge, not the sender's clock: the receiver draws a secret when it starts,
    and the challenge of a session in one period of CHALLENGE_PERIOD seconds is an HMAC of the
    session and the period under that secret. A reading is taken only if it carries its session's
    challenge of the present period or the one before, so no datagram made more than
    2 x CHALLENGE_PERIOD ago (less than `stale_after`) is ever taken, and a receiver that restarts
    knows no earlier challenge at all. A sender's clock would need an offset agreed at the start of
    a session, which is the moment a replay attacks; the challenge needs no agreed clock, and costs
    the sender one answer per period (`Challenge`, to the datagram's source)."""

    def __init__(self, key: bytes | None, allowed: set[str] | None = None, stale_after: float = STALE_AFTER,
                 clock=time.monotonic, send=None):
        self.key, self.allowed, self.stale_after, self.clock = key, allowed, stale_after, clock
        self.send = send
        self.size = _READING.size + (TAG_BYTES if key else 4)
        self.magic = KEYED_MAGIC if key else MAGIC
        self.secret = os.urandom(KEY_BYTES)
        self._failures = _Buckets(FAILURES, FAILURE_BURST, SOURCES_TRACKED)
        self._all_failures = _Buckets(ALL_FAILURES, ALL_FAILURES, 1)
        self._replies = _Buckets(REPLY_RATE, REPLY_RATE, 1)
        self.live_source: tuple[str, int] | None = None  # where the live sensor's datagrams come from
        self.live: _Live | None = None
        self.reading: LeverReading | None = None  # the latest taken
        self.accepted = 0
        self.refused = dict.fromkeys(REASONS, 0)
        self.refused_since = dict.fromkeys(REASONS, 0)  # since the last reading taken

    def challenge_for(self, session: int, epoch: int) -> bytes:
        """The challenge a reading of `session` answers in challenge period `epoch`."""
        return hmac.new(self.secret, _EPOCH.pack(session, epoch), hashlib.sha256).digest()[:CHALLENGE_BYTES]

    def epoch(self) -> int:
        return int(self.clock() // CHALLENGE_PERIOD)

    def handle(self, data: bytes, source: tuple[str, int]) -> bool:
        """Check one datagram from `source` (host, port); True if it became the latest reading."""
        reason = self._reject_reason(data, source)
        if reason is not None:
            self.refuse(reason)
            if reason in _HASHED and source != self.live_source:
                now = self.clock()
                self._failures.spend(source, now)
                self._all_failures.spend(None, now)
            return False
        self.live_source = source
        self.accepted += 1
        self.refused_since = dict.fromkeys(REASONS, 0)
        return True

    def refuse(self, reason: str) -> None:
        self.refused[reason] += 1
        self.refused_since[reason] += 1

    def _reject_reason(self, data: bytes, source: tuple[str, int]) -> str | None:
        # the cheap checks first: a flood is dropped before any hashing
        if len(data) != self.size:
            return "size"
        if data[:4] != self.magic:
            return "magic"
        if self.allowed is not None and source[0] not in self.allowed:
            return "sender"
        now = self.clock()
        if source != self.live_source and not (self._failures.has(source, now) and self._all_failures.has(None, now)):
            return "rate"  # a source whose datagrams keep failing: not hashed again for a while
        try:
            reading = decode_datagram(data, self.key)
        except ValueError as error:
            return str(error).split(":", 1)[0]
        epoch = self.epoch()
        if reading.epoch not in (epoch, epoch - 1) or \
                not hmac.compare_digest(reading.challenge, self.challenge_for(reading.session, reading.epoch)):
            self._send_challenge(reading.session, epoch, source, now, refused=True)
            return "unchallenged"  # a new sender, an old challenge, or a recording played back
        live = self.live
        if live is not None and reading.session == live.session:
            if not is_newer(reading.sequence, live.sequence):
                return "replayed_or_reordered"
        elif live is not None and now - live.received_at <= self.stale_after:
            return "other_session"  # a second sender while the first still speaks
        else:  # the first reading, or a restarted sender taking over from a silent one
            live = self.live = _Live(reading.session, reading.sequence, now, renewed=reading.epoch)
        live.sequence, live.received_at = reading.sequence, now
        if reading.epoch != epoch and live.renewed != epoch:
            live.renewed = epoch  # its challenge expires after this period: the next one, before it does
            self._send_challenge(reading.session, epoch, source, now, refused=False, budgeted=False)
        self.reading = LeverReading(angle=reading.angle, position=np.full(3, np.nan),
                                    source=LeverSource.MEASURED, timestamp=now)
        return None

    def _send_challenge(self, session: int, epoch: int, source: tuple[str, int], now: float, refused: bool,
                        budgeted: bool = True) -> None:
        if self.send is None or (budgeted and not self._replies.spend(None, now)):
            return
        challenge = Challenge(session, epoch, self.challenge_for(session, epoch), refused)
        try:
            self.send(encode_challenge(challenge, self.key), source)
        except OSError:
            pass  # the sender is unreachable for now: it asks again with its next reading

    def latest(self) -> LeverReading | None:
        """The newest valid reading, or None when there is none or it is older than `stale_after`."""
        if self.reading is None or self.clock() - self.reading.timestamp > self.stale_after:
            return None
        return self.reading

    def stats(self) -> dict[str, int]:
        counts = {f"rejected_{reason}": n for reason, n in self.refused.items() if n}
        return {"accepted": self.accepted, **counts} if self.accepted else counts


def why_silent(refused_since: dict[str, int], address: tuple[str, int]) -> str:
    """One line on why there is no fresh reading: nothing arrives, or what arrives is refused."""
    host, port = address
    count = sum(refused_since.values())
    if not count:
        return (f"no lever datagram arrives on {host}:{port}: is `mimir lever-sensor send` running on the "
                f"Raspberry Pi, sending to this machine's address and port {port}?")
    if refused_since["tag"] * 2 > count:
        return (f"{count} lever datagrams arrived and {refused_since['tag']} failed their tag: the Raspberry Pi's "
                f"key is not this one (copy the same key file to both sides)")
    reasons = ", ".join(f"{n} {reason}" for reason, n in sorted(refused_since.items(), key=lambda kv: -kv[1]) if n)
    return f"{count} lever datagrams arrived and were refused ({reasons})"


_PUBLISH_EVERY = 256  # datagrams between two copies of the counts to the host's process
_BATCH = 32  # datagrams read from the public socket between two looks at the live sensor's


def _session_socket(public: socket.socket, source: tuple[str, int]) -> socket.socket:
    """A socket on the link's own port connected to the live sensor: the kernel hands it that
    sensor's datagrams, in a buffer of their own that a flood of the public socket cannot fill."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    sock.bind(public.getsockname())
    sock.connect(source)
    sock.setblocking(False)
    return sock


def _serve(public: socket.socket, gate: LinkGate, reading, counts, parent) -> None:
    """The receiving process: reads every datagram as it comes, through `gate`, and copies the latest
    reading and the counts to shared memory; ends when the host's end of `parent` closes. The live
    sensor's datagrams come on a socket of their own, read before every batch of the public one."""
    gate.send = public.sendto
    public.setblocking(False)
    buffer = bytearray(RECEIVE_LIMIT)
    session, session_source = None, None
    unpublished = 0

    def publish():
        with counts.get_lock():
            counts[:] = [gate.accepted, *gate.refused.values(), *gate.refused_since.values()]

    def take(sock, known_source) -> bool:
        """One datagram from `sock` through the gate; False when none is waiting."""
        nonlocal session, session_source, unpublished
        try:
            size, source = sock.recvfrom_into(buffer)
        except (BlockingIOError, ConnectionRefusedError):  # nothing waiting, or an ICMP for a reply
            return False
        source = known_source or source
        if size != gate.size:
            gate.refuse("size")  # most of a flood: dropped before anything is copied
        elif gate.handle(bytes(buffer[:size]), source):
            with reading.get_lock():
                reading[:] = [1.0, gate.reading.angle, gate.reading.timestamp]
            if source != session_source:
                if session is not None:
                    session.close()
                session, session_source = _session_socket(public, source), source
        unpublished += 1
        if unpublished >= _PUBLISH_EVERY:
            publish()
            unpublished = 0
        return True

    while True:
        try:
            while session is not None and take(session, session_source):
                pass
            batch = 0
            while batch < _BATCH and take(public, None):
                batch += 1
        except OSError:
            return  # the socket is gone
        if batch < _BATCH:  # both drained: wait for the next datagram
            publish()
            unpublished = 0
            waiting = [public, parent] + ([session] if session is not None else [])
            if parent in select.select(waiting, [], [], 1.0)[0]:
                return  # the host closed the link, or is gone


class LeverReceiver:
    """The host side: a process of its own receives and checks every datagram (`LinkGate`), so a
    flood neither waits on the control loop nor makes it wait; the latest good reading and the
    counts are read here."""

    def __init__(self, bind: tuple[str, int] = ("0.0.0.0", PORT), allowed_senders: list[str] | None = None,
                 stale_after: float = STALE_AFTER, key: bytes | str | Path | None = None, insecure: bool = False):
        if not (isinstance(stale_after, (int, float)) and math.isfinite(stale_after) and stale_after > 0):
            raise InvalidValue(f"stale_after must be a finite number of seconds > 0, got {stale_after}")
        self.key = self.check(bind[0], allowed_senders, key, insecure)
        self.allowed = allowed_addresses(allowed_senders)
        self.stale_after = stale_after
        sock = self._bind(bind)
        self.address = sock.getsockname()
        self.gate = LinkGate(self.key, self.allowed, stale_after)  # the receiving process's, sent to it
        context = multiprocessing.get_context("spawn")
        self._reading = context.Array("d", 3)  # taken (0/1), angle, when (time.monotonic)
        self._counts = context.Array("q", 1 + 2 * len(REASONS))
        own_end, self._parent_end = context.Pipe(duplex=False)
        self._process = context.Process(target=_serve, args=(sock, self.gate, self._reading, self._counts, own_end),
                                        name="lever-receiver", daemon=True)
        try:
            self._process.start()
        finally:
            own_end.close()
            sock.close()  # the process has its own

    @staticmethod
    def _bind(bind: tuple[str, int]) -> socket.socket:
        """The link's public socket. It shares its port with the live sensor's socket (SO_REUSEPORT,
        this user's sockets only), so a plain socket is bound first: another listener refuses it."""
        sock = probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            probe.bind(bind)
            bind = probe.getsockname()  # port 0: the one the system chose
            probe.close()
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)  # a flood's slack
            sock.bind(bind)
        except OSError as error:
            sock.close()
            raise DeviceFault(f"cannot listen for the lever sensor on {bind[0]}:{bind[1]} ({error.strerror}); "
                              f"is another listener running?") from None
        return sock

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

    def challenge_for(self, session: int, epoch: int) -> bytes:
        return self.gate.challenge_for(session, epoch)

    def epoch(self) -> int:
        return self.gate.epoch()

    def latest(self) -> LeverReading | None:
        """The newest valid reading, or None when there is none or it is older than `stale_after`."""
        with self._reading.get_lock():
            taken, angle, at = self._reading[:]
        if not taken or time.monotonic() - at > self.stale_after:
            return None
        return LeverReading(angle=angle, position=np.full(3, np.nan), source=LeverSource.MEASURED, timestamp=at)

    def _published(self) -> tuple[int, dict[str, int], dict[str, int]]:
        with self._counts.get_lock():
            values = self._counts[:]
        n = len(REASONS)
        return values[0], dict(zip(REASONS, values[1:1 + n])), dict(zip(REASONS, values[1 + n:]))

    def stats(self) -> dict[str, int]:
        accepted, refused, _ = self._published()
        counts = {f"rejected_{reason}": count for reason, count in refused.items() if count}
        return {"accepted": accepted, **counts} if accepted else counts

    def why_silent(self) -> str:
        return why_silent(self._published()[2], self.address)

    def alive(self) -> bool:
        return self._process.is_alive()

    def close(self) -> None:
        if self._parent_end.closed:
            return
        self._parent_end.close()  # the receiving process sees it and ends
        self._process.join(timeout=2.0)
        if self._process.is_alive():
            self._process.kill()
            self._process.join()
