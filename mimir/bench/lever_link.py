"""`mimir bench lever-link`: the share of the real sensor's readings the host takes while another
program floods its port with bad datagrams (wrong tags, a recording from an earlier receiver, junk of
every size), each side in its own process over loopback, with the receiver's thread sharing its
process with a busy main thread as it does in a demo."""

from __future__ import annotations

import multiprocessing
import random
import socket
import tempfile
import time
from pathlib import Path

from rig.lever_link import (
    KEYED_MAGIC,
    Datagram,
    LeverReceiver,
    LeverSender,
    encode_datagram,
    load_key,
    write_key,
)

RAW = 512  # the ADC count the real sensor reads
DRAIN = 0.3  # s after the flood for the datagrams still queued to be read
VARIANTS = 1024  # distinct bad datagrams the flood cycles through


class _FixedAdc:
    def read_raw(self) -> int:
        return RAW


def _send_readings(address, key_file: str, rate: float, sent, ready, stop) -> None:
    sender = LeverSender(_FixedAdc(), address, rate=rate, key=key_file)
    send_once = sender.send_once

    def counted():
        reading = send_once()
        with sent.get_lock():
            sent.value += 1
        return reading

    sender.send_once = counted
    ready.set()
    try:
        sender.run(stop)
    finally:
        sender.close()


def bad_datagrams(key: bytes, recording: list[bytes], seed: int) -> list[bytes]:
    """VARIANTS bad datagrams: a third wrongly tagged, a third a recording, a third junk."""
    rng = random.Random(seed)
    size = len(recording[0])
    made = []
    for i in range(VARIANTS):
        if i % 3 == 0:
            made.append(KEYED_MAGIC + rng.randbytes(size - len(KEYED_MAGIC)))
        elif i % 3 == 1:
            made.append(recording[i % len(recording)])
        else:
            made.append(rng.randbytes(rng.randrange(0, 1500)))
    return made


def _flood(address, datagrams: list[bytes], count: int, sources: int, ready, go, took) -> None:
    sockets = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(sources)]
    ready.set()
    go.wait()
    began = time.perf_counter()
    for i in range(count):
        try:
            sockets[i % sources].sendto(datagrams[i % len(datagrams)], address)
        except OSError:  # the loopback's own buffer is full: the datagram is lost as it would be
            pass
    took.value = time.perf_counter() - began
    for each in sockets:
        each.close()


def _busy_until(done) -> int:
    """Keep this thread on the interpreter, as a control loop does, until `done()`; the laps run."""
    laps = 0
    while not done():
        sum(i * i for i in range(2000))
        laps += 1
    return laps


def benchmark(flood: int = 100_000, rate: float = 200.0, sources: int = 1, seed: int = 0) -> dict:
    context = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory() as folder:
        key_file = write_key(Path(folder) / "lever.key")
        key = load_key(key_file)
        earlier = LeverReceiver(("127.0.0.1", 0), key=key)
        recording = [encode_datagram(Datagram(7, n, earlier.epoch(), earlier.challenge_for(7, earlier.epoch()),
                                              0.0, -1.0, 100), key) for n in range(1, 61)]
        earlier.close()
        receiver = LeverReceiver(("127.0.0.1", 0), key=key)
        sent, sender_ready, stop = context.Value("l", 0), context.Event(), context.Event()
        flood_ready, go, took = context.Event(), context.Event(), context.Value("d", 0.0)
        sender = context.Process(target=_send_readings, args=(receiver.address, str(key_file), rate, sent,
                                                               sender_ready, stop))
        flooder = context.Process(target=_flood, args=(receiver.address, bad_datagrams(key, recording, seed),
                                                       flood, sources, flood_ready, go, took))
        try:
            sender.start()
            flooder.start()
            sender_ready.wait(60)
            flood_ready.wait(60)
            time.sleep(0.5)  # the sensor's session is established
            accepted_before, sent_before = receiver.stats().get("accepted", 0), sent.value
            go.set()
            _busy_until(lambda: not flooder.is_alive())
            stop.set()
            sender.join(10)
            time.sleep(DRAIN)
            counts = receiver.stats()
        finally:
            stop.set()
            go.set()
            for process in (sender, flooder):
                process.join(10)
                if process.is_alive():
                    process.kill()
            receiver.close()
    readings = sent.value - sent_before
    taken = counts.get("accepted", 0) - accepted_before
    return {"flood": flood, "sources": sources, "flood_seconds": took.value, "flood_rate": flood / max(took.value, 1e-9),
            "sensor_rate": rate, "readings_sent": readings, "readings_taken": taken,
            "share_taken": taken / readings if readings else 0.0,
            "refused": {k.removeprefix("rejected_"): v for k, v in counts.items() if k.startswith("rejected_")}}


def format_table(figures: dict) -> str:
    refused = ", ".join(f"{reason} {n}" for reason, n in sorted(figures["refused"].items(), key=lambda kv: -kv[1]))
    return (f"flood of {figures['flood']:,} bad datagrams from {figures['sources']} source(s) in "
            f"{figures['flood_seconds']:.2f} s ({figures['flood_rate']:,.0f} a second), the sensor at "
            f"{figures['sensor_rate']:g} Hz:\n"
            f"readings taken {figures['readings_taken']}/{figures['readings_sent']} = {figures['share_taken']:.3f} "
            f"(a reading in flight as the count starts may be taken and not counted as sent)\n"
            f"refused: {refused}")
