import math
import random
import socket
import struct
import threading
import time
import zlib

import pytest

from models import lever
from models.errors import InvalidValue
from rig.lever_link import (
    ADC_BITS,
    DATAGRAM_SIZE,
    Datagram,
    LeverReceiver,
    LeverSender,
    LinkGate,
    Mcp3001,
    decode_datagram,
    decode_mcp3001,
    encode_datagram,
    load_key,
)


def encode_mcp3001(raw: int) -> bytes:
    """What the ADC puts on the wire for `raw` (the two unknown bits read as 1): the fake SPI device's side."""
    if not 0 <= raw < 2 ** ADC_BITS:
        raise ValueError(f"raw count {raw} is outside 10 bits")
    b1, b2, b3 = raw >> 1 & 1, raw >> 2 & 1, raw >> 3 & 1
    return bytes([0xC0 | raw >> 5, (raw & 0x1F) << 3 | b1 << 2 | b2 << 1 | b3])


class FakeSpi:
    """An spidev stand-in wired to an MCP3001 whose input reads `raw`."""

    def __init__(self, raw: int):
        self.raw = raw
        self.transfers = 0

    def xfer2(self, data):
        assert data == [0, 0]  # 16 clocks, nothing to send: the MCP3001 has no input pin
        self.transfers += 1
        return list(encode_mcp3001(self.raw))


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def answering(rx: LeverReceiver, session: int, sequence: int, angle: float, raw: int = 500, key=None,
              epoch: int | None = None) -> bytes:
    """A reading of `session` carrying the challenge `rx` gives it now (or in period `epoch`), as a sender
    that heard the challenge would send it."""
    epoch = rx.epoch() if epoch is None else epoch
    return encode_datagram(Datagram(session, sequence, epoch, rx.challenge_for(session, epoch), 0.0, angle, raw), key)


SOURCE = ("127.0.0.1", 40000)


def test_mcp3001_bytes_follow_the_datasheet_layout():
    # raw 0b10_1100_1101 = 717: byte 0 = ?? 0 B9..B5 = 11 0 10110, byte 1 = B4..B0 B1 B2 B3 = 01101 0 1 1
    assert encode_mcp3001(0b1011001101) == bytes([0b11010110, 0b01101011])
    assert decode_mcp3001(bytes([0b11010110, 0b01101011])) == 717
    assert all(decode_mcp3001(encode_mcp3001(raw)) == raw for raw in range(1024))


def test_a_garbled_transfer_is_refused():
    good = encode_mcp3001(600)
    with pytest.raises(ValueError, match="null bit"):
        decode_mcp3001(bytes([good[0] | 0x20, good[1]]))
    with pytest.raises(ValueError, match="garbled"):
        decode_mcp3001(bytes([good[0], good[1] ^ 0b100]))


def test_calibration_is_configurable_and_checked():
    assert lever.Calibration().to_angle(917) == pytest.approx(math.radians(98))
    assert lever.Calibration(raw_low=0, angle_low=-1.0, raw_high=1000, angle_high=1.0).to_angle(500) == 0.0
    with pytest.raises(ValueError, match="raw counts"):
        lever.Calibration(raw_low=900, raw_high=100)


@pytest.fixture()
def receiver():
    rx = LeverReceiver(bind=("127.0.0.1", 0), allowed_senders=["127.0.0.1"])
    yield rx
    rx.close()


def wait_for(predicate, timeout=2.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def test_sender_to_receiver_over_loopback(receiver):
    spi = FakeSpi(raw=520)
    sender = LeverSender(Mcp3001(spi), receiver.address, rate=50.0)
    stop = threading.Event()
    thread = threading.Thread(target=sender.run, args=(stop,))
    thread.start()
    try:
        assert wait_for(lambda: receiver.stats().get("accepted", 0) >= 5)
        asking = receiver.stats()["rejected_unchallenged"]  # the readings sent before it had a challenge
        reading = receiver.latest()
        assert reading.angle == pytest.approx(lever.Calibration().to_angle(520))
        spi.raw = 300
        assert wait_for(lambda: receiver.latest().angle == pytest.approx(lever.Calibration().to_angle(300)))
    finally:
        stop.set()
        thread.join()
        sender.close()
    stats = receiver.stats()  # once it has its challenge, every reading answers it as it ages
    assert set(stats) == {"accepted", "rejected_unchallenged"} and stats["rejected_unchallenged"] == asking


def test_reading_goes_stale_and_comes_back():
    clock = Clock()
    rx = LinkGate(None, clock=clock)
    assert rx.latest() is None
    assert rx.handle(answering(rx, 7, 1, 0.3), SOURCE)
    clock.now += 0.4
    assert rx.latest().angle == 0.3
    clock.now += 0.2
    assert rx.latest() is None  # 0.6 s without a valid reading
    assert rx.handle(answering(rx, 7, 2, 0.4, 520), SOURCE)
    assert rx.latest().angle == 0.4


def test_replayed_reordered_and_foreign_datagrams_are_refused():
    clock = Clock()
    rx = LinkGate(None, {"10.0.0.5"}, clock=clock)
    pi = ("10.0.0.5", 40000)
    first = answering(rx, 1, 10, 0.1)
    assert rx.handle(first, pi)
    assert not rx.handle(first, pi)  # replayed
    assert not rx.handle(answering(rx, 1, 9, 0.2), pi)  # reordered
    assert not rx.handle(answering(rx, 1, 11, 0.2), ("10.0.0.6", 40000))  # not allowed
    assert not rx.handle(answering(rx, 2, 1, 0.2), pi)  # another session
    clock.now += 1.0  # the first sender went quiet: a restarted sender is believed
    assert rx.handle(answering(rx, 2, 1, 0.2), pi)
    stats = rx.stats()
    assert stats["rejected_replayed_or_reordered"] == 2 and stats["rejected_sender"] == 1
    assert stats["rejected_other_session"] == 1 and stats["accepted"] == 2


def malformed_datagrams(rng: random.Random, count: int, answer):
    """Every kind of bad datagram, `count` in all; `answer(sequence=...)` makes a reading carrying the
    receiver's challenge."""
    def with_crc(body):
        return body + struct.pack("!I", zlib.crc32(body))

    def packed(angle=0.1, sent_at=0.0, raw=500, magic=b"MLR1", sequence=1):
        return with_crc(struct.pack("!4sIIQ8sddH", magic, 1, sequence, 0, bytes(8), sent_at, angle, raw))

    makers = [
        lambda: bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 80))),  # random bytes
        lambda: b"",
        lambda: bytes(rng.getrandbits(8) for _ in range(rng.randrange(DATAGRAM_SIZE + 1, 1500))),  # oversize
        lambda: struct.pack("!d", 0.5),  # the thesis's bare float
        lambda: packed(angle=float("nan")),
        lambda: packed(angle=float("inf")),
        lambda: packed(angle=-float("inf")),
        lambda: packed(angle=rng.choice([1e300, -1e300, 3.2, -40.0])),
        lambda: packed(sent_at=float("nan")),
        lambda: packed(raw=rng.randrange(1024, 65536)),
        lambda: packed(magic=b"MLV1"),
        lambda: packed()[:-1] + bytes([packed()[-1] ^ 0xFF]),  # bad CRC
        lambda: packed(sequence=0),  # no challenge, and behind the accepted reading
        lambda: answer(sequence=rng.randrange(0, 5)),  # the receiver's challenge, behind: a replay
    ]
    for i in range(count):
        yield makers[i % len(makers)]()


@pytest.fixture()
def patient_receiver():
    """A receiver whose reading outlasts a long fuzz run (the run's length is the machine's)."""
    rx = LeverReceiver(bind=("127.0.0.1", 0), allowed_senders=["127.0.0.1"], stale_after=600.0)
    yield rx
    rx.close()


def test_fuzz_malformed_datagrams_are_never_accepted(patient_receiver):
    receiver = patient_receiver
    rng = random.Random(1234)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    good = answering(receiver, 1, 5, 0.25)
    sender.sendto(good, receiver.address)
    assert wait_for(lambda: receiver.latest() is not None)
    sent = 0
    for datagram in malformed_datagrams(rng, 3000, lambda sequence: answering(receiver, 1, sequence, 0.3)):
        sender.sendto(datagram, receiver.address)
        sent += 1
        if sent % 50 == 0:
            time.sleep(0.005)  # let the receiver drain its buffer: loopback UDP drops on overflow
    assert wait_for(lambda: sum(receiver.stats().values()) >= sent + 1, timeout=5.0)
    stats = receiver.stats()
    assert stats["accepted"] == 1
    assert sum(v for k, v in stats.items() if k.startswith("rejected_")) == sent
    assert receiver.latest().angle == 0.25  # still the one good reading
    assert receiver.alive()
    sender.close()


def test_the_decoder_names_what_is_wrong():
    for data, reason in ((b"", "size"), (encode_datagram(Datagram(1, 1, 0, bytes(8), 0.0, 5.0, 1)), "range")):
        with pytest.raises(ValueError, match=reason):
            decode_datagram(data)


def listen_while_sending(raw: int, *options, key=None, extra=lambda sequence: []) -> int:
    """`mimir lever-sensor listen` on a free loopback port for 1.2 s while a sender of the ADC count
    `raw` (with `key`) sends to it at 20 Hz, and a second socket sends it `extra(n)` as often; its exit code."""
    from mimir.cli import main

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    stop = threading.Event()
    sender = LeverSender(Mcp3001(FakeSpi(raw)), ("127.0.0.1", port), rate=20.0, key=key)

    def send_extra():
        target = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sequence = 0
        while not stop.wait(0.05):
            sequence += 1
            for datagram in extra(sequence):
                target.sendto(datagram, ("127.0.0.1", port))
        target.close()

    threads = [threading.Thread(target=sender.run, args=(stop,)), threading.Thread(target=send_extra)]
    for thread in threads:
        thread.start()
    try:
        return main(["lever-sensor", "listen", "--bind", f"127.0.0.1:{port}", *options, "--seconds", "1.2"])
    finally:
        stop.set()
        for thread in threads:
            thread.join()
        sender.close()


def test_listen_command_reports_a_sender(capsys):
    assert listen_while_sending(500) == 0
    out = capsys.readouterr().out
    assert f"{math.degrees(lever.Calibration().to_angle(500)):+7.2f} deg" in out and "'accepted'" in out


def test_send_without_spi_hardware_says_what_is_missing(capsys):
    from mimir.cli import main

    assert main(["lever-sensor", "send", "--to", "127.0.0.1"]) == 2
    assert "spidev" in capsys.readouterr().err


def test_with_a_key_a_forgery_is_refused_and_the_real_sender_goes_on(tmp_path):
    from rig.lever_link import load_key, write_key

    key = load_key(write_key(tmp_path / "lever.key"))
    assert (tmp_path / "lever.key").stat().st_mode & 0o777 == 0o600 and len(key) == 32
    clock = Clock()
    rx = LinkGate(key, clock=clock)
    assert rx.handle(answering(rx, 77, 1, 0.1, key=key), SOURCE)
    forged = (77, 2 ** 32 - 1, -1.5, 124)  # session and challenge are plain on the wire
    assert not rx.handle(answering(rx, *forged), SOURCE)  # unkeyed
    assert not rx.handle(answering(rx, *forged, key=b"guessed-key-guessed-key"), SOURCE)
    assert rx.handle(answering(rx, 77, 2, 0.2, 520, key=key), SOURCE)
    assert rx.latest().angle == 0.2
    clock.now += 1.0  # the sender restarts: its new session takes over from the stale one
    assert rx.handle(answering(rx, 78, 1, 0.3, 540, key=key), SOURCE)
    stats = rx.stats()
    assert stats["rejected_size"] == 1 and stats["rejected_tag"] == 1 and stats["accepted"] == 3


def lever_key(tmp_path) -> bytes:
    from rig.lever_link import load_key, write_key

    key_file = tmp_path / "lever.key"
    if not key_file.exists():
        write_key(key_file)
    return load_key(key_file)


def keyed_gate(tmp_path, clock):
    key = lever_key(tmp_path)
    return key, LinkGate(key, clock=clock)


def keyed_receiver(tmp_path):
    key = lever_key(tmp_path)
    return key, LeverReceiver(bind=("127.0.0.1", 0), key=key)


def test_a_recorded_datagram_played_back_later_is_refused(tmp_path):
    clock = Clock()
    key, rx = keyed_gate(tmp_path, clock)
    recorded = answering(rx, 5, 1, 0.1, key=key)
    clock.now += 0.401  # two challenge periods and a bit after it was made
    assert not rx.handle(recorded, SOURCE)
    clock.now += 3600.0  # an hour on: a valid tag, a challenge long expired
    assert not rx.handle(recorded, SOURCE)
    assert rx.stats() == {"rejected_unchallenged": 2}


def test_a_pause_of_the_live_sensor_lets_no_recording_in_and_bans_no_session(tmp_path):
    clock = Clock()
    key, rx = keyed_gate(tmp_path, clock)
    old_session = [answering(rx, 1, n, -1.0, key=key) for n in range(1, 21)]  # an earlier sender's
    clock.now += 5.0
    assert rx.handle(answering(rx, 2, 1, 0.3, key=key), SOURCE)  # the live sensor
    clock.now += 0.9  # it pauses (Wi-Fi): the recording is played back
    assert not any(rx.handle(datagram, SOURCE) for datagram in old_session)
    assert rx.handle(answering(rx, 2, 2, 0.35, key=key), SOURCE)  # and the live one goes on
    clock.now += 0.9  # a second real sender takes over while the first is silent...
    assert rx.handle(answering(rx, 3, 1, 0.4, key=key), SOURCE)
    clock.now += 0.9  # ...and when that one is silent, the first comes back: nobody was banned
    assert rx.handle(answering(rx, 2, 3, 0.45, key=key), SOURCE)
    assert rx.latest().angle == 0.45
    assert rx.stats()["rejected_unchallenged"] == 20


def run_sender(sender: LeverSender, until, timeout: float = 3.0) -> bool:
    """Run `sender` in a thread until `until()` holds (True) or `timeout` s pass (False)."""
    stop = threading.Event()
    thread = threading.Thread(target=sender.run, args=(stop,))
    thread.start()
    try:
        return wait_for(until, timeout)
    finally:
        stop.set()
        thread.join()


def test_a_restarted_receiver_never_takes_an_old_session_and_takes_the_real_one(tmp_path):
    clock = Clock()
    key, first = keyed_gate(tmp_path, clock)
    recording = [answering(first, 9, n, -1.2, key=key) for n in range(1, 61)]
    _, receiver = keyed_receiver(tmp_path)  # a new demo, at once
    sender = LeverSender(Mcp3001(FakeSpi(600)), receiver.address, rate=50.0, key=key)
    try:
        injector = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for datagram in recording:  # played back just before the real sensor's first reading
            injector.sendto(datagram, receiver.address)
        injector.close()
        assert run_sender(sender, lambda: receiver.stats().get("accepted", 0) >= 20)
        assert receiver.latest().angle == pytest.approx(lever.Calibration().to_angle(600))
        stats = receiver.stats()
        assert stats["rejected_unchallenged"] + stats.get("rejected_rate", 0) >= 60  # none of the recording
        assert "rejected_other_session" not in stats
    finally:
        sender.close()
        receiver.close()


def test_the_sequence_wraps_at_2_to_the_32(receiver):
    sender = LeverSender(Mcp3001(FakeSpi(500)), receiver.address, rate=100.0)
    sender.sequence = 2 ** 32 - 3
    try:
        assert run_sender(sender, lambda: receiver.stats().get("accepted", 0) >= 8)
    finally:
        sender.close()
    assert sender.sequence < 100 and "rejected_replayed_or_reordered" not in receiver.stats()


def test_a_flood_from_one_source_is_dropped_before_it_is_hashed_and_the_sensor_goes_on(tmp_path):
    clock = Clock()
    key, earlier = keyed_gate(tmp_path, clock)
    replay = answering(earlier, 4, 1, 0.2, key=key)  # recorded from an earlier receiver
    rx = LinkGate(key, clock=clock)
    bad_tag = replay[:-1] + bytes([replay[-1] ^ 1])
    flooder = ("127.0.0.1", 50000)
    for n in range(10_000):  # all within one instant of the receiver's clock
        rx.handle(bad_tag if n % 2 else replay, flooder)
    stats = rx.stats()
    assert stats["rejected_rate"] >= 9_900  # refused by the source's budget, never hashed
    assert rx.handle(answering(rx, 4, 2, 0.3, key=key), SOURCE)  # the real sensor, its own port
    assert rx.latest().angle == 0.3


def test_the_receiver_says_why_it_has_no_reading(tmp_path):
    from rig.lever_link import load_key, write_key

    _, receiver = keyed_receiver(tmp_path)
    other_key = load_key(write_key(tmp_path / "other.key"))
    sender = LeverSender(Mcp3001(FakeSpi(500)), receiver.address, rate=50.0, key=other_key)
    try:
        assert "no lever datagram arrives" in receiver.why_silent()
        assert run_sender(sender, lambda: receiver.stats().get("rejected_tag", 0) >= 5)
        assert receiver.latest() is None
        assert "failed their tag: the Raspberry Pi's key is not this one" in receiver.why_silent()
    finally:
        sender.close()
        receiver.close()


@pytest.mark.parametrize("options, message", [
    (dict(bind=("0.0.0.0", 0)), "--insecure"),
    (dict(allowed_senders="127.0.0.1"), "list of addresses"),
    (dict(stale_after=float("nan")), "stale_after"),
    (dict(key=b"short"), "16 bytes"),
])
def test_a_receiver_refuses_what_it_cannot_use(options, message):
    with pytest.raises(ValueError, match=message):
        LeverReceiver(**{"bind": ("127.0.0.1", 0), **options})
    LeverReceiver(bind=("0.0.0.0", 0), insecure=True).close()  # said out loud: taken


@pytest.mark.parametrize("rate", [-1.0, 0.0, float("nan"), float("inf"), 1e6])
def test_a_sender_refuses_a_rate_it_cannot_keep(rate):
    with pytest.raises(ValueError, match="rate"):
        LeverSender(Mcp3001(FakeSpi(500)), ("127.0.0.1", 9), rate=rate)


def test_a_sender_outlives_a_network_error():
    from collections import Counter

    sender = LeverSender(Mcp3001(FakeSpi(500)), ("127.0.0.1", 9), rate=200.0)
    calls = Counter()
    stop = threading.Event()
    real = sender.socket.sendto

    def flaky(data, target):
        calls["sent"] += 1
        if calls["sent"] <= 3:
            raise OSError(101, "Network is unreachable")
        if calls["sent"] >= 6:
            stop.set()
        return real(data, target)

    sender.socket = type("Flaky", (), {"sendto": staticmethod(flaky), "close": sender.socket.close,
                                       "fileno": sender.socket.fileno})()
    errors = Counter()
    sender.run(stop, errors)
    sender.close()
    assert errors["network"] == 3 and calls["sent"] >= 6


def test_the_link_commands_authenticate_and_refuse_what_they_cannot_use(tmp_path, capsys):
    from mimir.cli import main
    from rig.lever_link import load_key

    key_file = tmp_path / "lever.key"
    assert main(["lever-sensor", "keygen", "--out", str(key_file)]) == 0
    assert main(["lever-sensor", "keygen", "--out", str(key_file)]) == 2  # no silent replacement
    key = load_key(key_file)
    capsys.readouterr()
    unsigned = lambda n: [encode_datagram(Datagram(9, n, 0, bytes(8), 0.0, math.radians(80.0), 900))]  # noqa: E731
    assert listen_while_sending(400, "--key", str(key_file), key=key, extra=unsigned) == 0
    out = capsys.readouterr().out
    assert f"{math.degrees(lever.Calibration().to_angle(400)):+7.2f} deg" in out and "rejected_size" in out
    assert "+80.00" not in out
    for argv, message in ((["listen", "--bind", "0.0.0.0:0", "--seconds", "1"], "--insecure"),
                          (["listen", "--bind", "127.0.0.1:99999", "--seconds", "1"], "not a UDP port"),
                          (["listen", "--bind", "127.0.0.1:0", "--key", str(tmp_path / "none")], "keygen")):
        assert main(["lever-sensor", *argv]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
    with pytest.raises(SystemExit):
        main(["lever-sensor", "listen", "--seconds", "0"])  # argparse: must be > 0


def test_the_real_rig_without_a_key_is_refused_before_the_arm_is_touched(capsys):
    from mimir.cli import main

    assert main(["demo", "--rig", "omx", "--port", "/dev/does-not-exist"]) == 2
    assert "--insecure" in capsys.readouterr().err  # not the port's error: the link was checked first


def test_a_key_file_that_is_not_text_is_one_clear_error(tmp_path):
    binary = tmp_path / "run.mcap"
    binary.write_bytes(b"\x89MCAP0\r\n\x01\x00")
    with pytest.raises(InvalidValue, match="is not a lever link key"):
        load_key(binary)


def test_a_key_path_no_file_can_have_is_one_clear_error():
    with pytest.raises(InvalidValue, match="cannot read the lever link key .*not a file name"):
        load_key("key\x00")


def test_key_files_are_their_owner_s_and_no_error_shows_a_key(tmp_path, capsys):
    import os

    from mimir.cli import main
    from rig.lever_link import write_key

    key_file = tmp_path / "lever.key"
    key_file.write_text("00" * 32 + "\n")
    os.chmod(key_file, 0o644)
    with pytest.raises(InvalidValue, match="all zeros"):
        load_key(key_file)
    write_key(key_file)  # as keygen --force does, over a file others may read
    assert key_file.stat().st_mode & 0o777 == 0o600
    os.chmod(key_file, 0o640)
    with pytest.raises(InvalidValue, match=r"may be read by other users \(mode 640\); .*chmod 600"):
        load_key(key_file)
    secret = os.urandom(32).hex()  # typed where the key file's path goes
    assert main(["lever-sensor", "listen", "--bind", "127.0.0.1:0", "--seconds", "1", "--key", secret]) == 2
    err = capsys.readouterr().err
    assert "cannot read the lever link key file" in err and secret not in err and err.count("\n") == 1


def test_sender_names_resolve_or_are_refused_before_anything_opens(capsys):
    from mimir.cli import main

    receiver = LeverReceiver(("127.0.0.1", 0), allowed_senders=["localhost"])
    try:
        assert receiver.allowed == {"127.0.0.1"}  # a name, resolved: its datagrams are taken
    finally:
        receiver.close()
    with pytest.raises(InvalidValue, match="'not an address' is neither an IPv4 address nor a name"):
        LeverReceiver.check("127.0.0.1", ["not an address"])
    for argv, message in ((["demo", "--rig", "omx", "--port", "/dev/x", "--lever-port", "70000"], "is not a UDP port"),
                          (["demo", "--rig", "omx", "--port", "/dev/x", "--lever-bind", "127.0.0.1",
                            "--lever-allow", "not an address"], "neither an IPv4 address")):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and "/dev/x" not in err  # refused before the arm's port
