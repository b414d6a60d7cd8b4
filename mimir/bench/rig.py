"""`mimir bench rig`: the control loop's bus cycle (one sync read of the five servos' state and one
sync write of the four joints' goals) through the real dynamixel-sdk against the bus emulator on a
pseudo-terminal. On the real bus, add the wire (~0.3 ms for these packets at 1 Mbps) and the USB
adapter's latency timer."""

from __future__ import annotations

import time

import numpy as np

from rig.dynamixel import ALL_IDS, DynamixelArm
from rig.emulator import BusEmulator, Servo


def benchmark(cycles: int = 500, adapter_latency_ms: float = 0.0) -> dict:
    """`cycles` bus cycles through dynamixel-sdk against the emulator, behind a USB adapter whose
    latency timer is `adapter_latency_ms` (0: none)."""
    bus = BusEmulator([Servo(i) for i in ALL_IDS], adapter_latency=adapter_latency_ms / 1000.0)
    arm = None
    times = []
    try:
        arm = DynamixelArm(bus.port)
        q = arm.state().q
        for k in range(cycles):
            began = time.perf_counter()
            arm.state()
            arm.move(q + 0.05 * np.sin(0.1 * k), 0.05)
            times.append(time.perf_counter() - began)
    finally:
        if arm is not None:
            arm.close()
        bus.close()
    ms = np.array(times) * 1e3
    return {"cycles": cycles, "adapter_latency_ms": adapter_latency_ms,
            "cycle_ms": {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
                         "max": float(ms.max())}}


def format_table(figures: dict) -> str:
    c = figures["cycle_ms"]
    behind = f", behind a {figures['adapter_latency_ms']:g} ms adapter latency timer" if figures["adapter_latency_ms"] else ""
    return (f"{figures['cycles']} bus cycles (sync read of 5 servos + sync write of 4 joints) against the emulator"
            f"{behind}:\n"
            f"p50 {c['p50']:.2f} ms  p99 {c['p99']:.2f} ms  max {c['max']:.2f} ms")
