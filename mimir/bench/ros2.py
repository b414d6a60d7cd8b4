"""`mimir bench ros2`: command-to-arm latency through the ROS 2 bridge on loopback.

`mimir ros2 bridge` runs in a process of its own on the simulated rig, kept to the wall clock; this
process publishes a JointTrajectory every `1/rate` s for `seconds` (a small wave about home, each
stamped as it is sent) and reads the bridge's own count: commands taken and dropped, and from a
command's stamp to the arm's first filtered step toward it, p50 and p99.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time

import numpy as np

from models import omx

BRIDGE_START = 20.0  # s the bridge may take to come up (imports, the filter's model)
READY = "the safety filter between"


def benchmark(seconds: float = 10.0, rate: float = 20.0) -> dict:
    import rclpy
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from mimir.ros2_bridge import COMMAND_TOPIC, JOINT_NAMES

    bridge = subprocess.Popen([sys.executable, "-m", "mimir", "ros2", "bridge", "--seconds", str(seconds + 4.0)],
                              stdout=subprocess.PIPE, text=True, env={**os.environ, "MUJOCO_GL": "egl"})
    try:
        _wait_for(bridge, READY)
        if not rclpy.ok():
            rclpy.init()
        node = rclpy.create_node("mimir_bench_commander")
        publisher = node.create_publisher(JointTrajectory, COMMAND_TOPIC, 10)
        time.sleep(2.0)  # discovery
        sent, began = 0, time.monotonic()
        while time.monotonic() - began < seconds:
            message = JointTrajectory()
            message.header.stamp = node.get_clock().now().to_msg()
            message.joint_names = list(JOINT_NAMES)
            point = JointTrajectoryPoint()
            point.positions = [float(v) for v in omx.HOME + [0.0, 0.1 * np.sin(sent / 10.0), 0.0, 0.0]]
            point.time_from_start = Duration(sec=0, nanosec=int(0.5e9))
            message.points = [point]
            publisher.publish(message)
            sent += 1
            time.sleep(1.0 / rate)
        node.destroy_node()
        out, _ = bridge.communicate(timeout=60)
    finally:
        if bridge.poll() is None:
            bridge.kill()
    return {"seconds": seconds, "rate_hz": rate, "sent": sent, **_bridge_figures(out)}


def _wait_for(process: subprocess.Popen, text: str) -> None:
    deadline = time.monotonic() + BRIDGE_START
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if text in line:
            return
        if not line and process.poll() is not None:
            raise RuntimeError(f"the bridge ended before it was ready (exit {process.returncode})")
    raise RuntimeError(f"the bridge was not ready within {BRIDGE_START:g} s")


def _bridge_figures(out: str) -> dict:
    taken = re.search(r"(\d+) commands taken, dropped (.*?)(;|$)", out, re.M)
    latency = re.search(r"p50 ([\d.]+) ms, p99 ([\d.]+) ms", out)
    return {"taken": int(taken.group(1)) if taken else 0, "dropped": taken.group(2) if taken else "?",
            "latency_ms": {"p50": float(latency.group(1)), "p99": float(latency.group(2))} if latency else None}


def format_table(figures: dict) -> str:
    latency = figures["latency_ms"]
    text = "none measured" if latency is None else f"p50 {latency['p50']:.1f} ms, p99 {latency['p99']:.1f} ms"
    return (f"{figures['sent']} trajectories sent at {figures['rate_hz']:g} Hz for {figures['seconds']:g} s: "
            f"{figures['taken']} taken, dropped {figures['dropped']}; command to arm {text}")
