"""`mimir ros2 bridge` in one process: a ROS 2 node commands the simulated arm through the filter."""

import json
import math
import os

import numpy as np
import pytest
import rclpy  # the ros2 extra is in the test environment
from builtin_interfaces.msg import Duration
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from mimir.rigs import sim_rig
from mimir.ros2_bridge import COMMAND_TOPIC, SAFETY_TOPIC, STATE_TOPIC, Bridge
from models import omx

# each test process on a ROS 2 domain of its own (read when a node starts), on this machine only: two
# test workers' bridges and commanders would otherwise hear each other, and anything on the network
_worker = os.environ.get("PYTEST_XDIST_WORKER", "")  # gw0, gw1, ... under pytest-xdist
os.environ["ROS_DOMAIN_ID"] = str(20 + (int(_worker[2:]) + 1 if _worker else 0))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


@pytest.fixture
def bridge():
    made = Bridge(sim_rig())
    yield made
    made.rig.close()
    made.close()


def trajectory(node, names, positions, seconds=1.0, stamp_offset=0.0):
    message = JointTrajectory()
    message.header.stamp = (node.get_clock().now() + rclpy.duration.Duration(seconds=stamp_offset)).to_msg()
    message.joint_names = list(names)
    point = JointTrajectoryPoint()
    point.positions = [float(p) for p in positions]
    point.time_from_start = Duration(sec=int(seconds), nanosec=int((seconds % 1) * 1e9))
    message.points = [point]
    return message


def drive(bridge, message, ticks: int) -> tuple[list, list]:
    """Publish `message` from a node of the test's, run the bridge `ticks` periods; what it published."""
    node = rclpy.create_node("commander")
    bridge.executor.add_node(node)
    states, reports = [], []
    node.create_subscription(JointState, STATE_TOPIC, states.append, 50)
    node.create_subscription(String, SAFETY_TOPIC, lambda m: reports.append(json.loads(m.data)), 50)
    publisher = node.create_publisher(JointTrajectory, COMMAND_TOPIC, 10)
    for _ in range(5):
        bridge.executor.spin_once(timeout_sec=0.01)  # let discovery match them
    publisher.publish(message)
    clearances = []
    for _ in range(ticks):
        bridge.tick()
        bridge.executor.spin_once(timeout_sec=0.0)
        clearances.append(bridge.rig.simulated.collisions())
    bridge.executor.remove_node(node)
    node.destroy_node()
    return states, reports, clearances


def test_a_safe_trajectory_is_followed_within_a_degree_and_the_joint_states_are_published(bridge):
    goal = omx.HOME + np.array([0.0, 0.3, -0.2, 0.1])
    states, reports, _ = drive(bridge, trajectory(bridge.node, ("joint4", "joint2", "joint3"), goal[[3, 1, 2]]), 60)
    q = bridge.rig.arm.state().q
    assert np.degrees(np.abs(q - goal)).max() < 1.0 and bridge.accepted == 1
    assert states and list(states[-1].name) == ["joint1", "joint2", "joint3", "joint4", "gripper"]
    assert np.allclose(states[-1].position[:4], q, atol=0.02) and "intervened" in reports[-1]


def test_a_trajectory_into_the_floor_is_held_d_safe_clear(bridge):
    into_floor = [0.0, 1.5, 1.3, 1.0]  # tool far below the floor
    _, reports, collisions = drive(bridge, trajectory(bridge.node, ("joint1", "joint2", "joint3", "joint4"),
                                                      into_floor, seconds=1.0), 80)
    assert not any(collisions) and any(r["intervened"] for r in reports)
    from safety.model import SafetyModel

    model = SafetyModel(bridge.rig.lever_x)
    state = bridge.rig.arm.state()
    model.set_configuration(state.q, state.gripper, bridge.rig.simulated.lever_angle())
    assert model.clearances().closest()[0] > bridge.filter.config.d_safe - 0.004  # the servos' following error


@pytest.mark.parametrize("names, positions, stamp_offset, why", [
    (("joint2", "elbow"), (0.1, 0.2), 0.0, "names"),
    (("joint2", "joint2"), (0.1, 0.2), 0.0, "names"),
    (("joint2", "joint3"), (0.1,), 0.0, "lengths"),
    (("joint2",), (math.nan,), 0.0, "not finite"),
    (("joint2",), (0.5,), -1.0, "stale"),
])
def test_a_malformed_or_stale_command_is_dropped_counted_and_the_arm_held(bridge, names, positions, stamp_offset, why):
    before = bridge.rig.arm.state().q
    _, reports, _ = drive(bridge, trajectory(bridge.node, names, positions, stamp_offset=stamp_offset), 20)
    assert bridge.dropped[why] == 1 and bridge.accepted == 0 and reports[-1]["dropped"] == {why: 1}
    assert np.abs(bridge.rig.arm.state().q - before).max() < 0.01


def test_bench_ros2_sends_trajectories_to_a_bridge_of_its_own_and_every_one_is_taken(tmp_path):
    from mimir.cli import main

    path = tmp_path / "ros2.json"
    assert main(["bench", "ros2", "--seconds", "2", "--json", str(path)]) == 0
    figures = json.loads(path.read_text())
    assert figures["sent"] > 10 and figures["taken"] == figures["sent"] and figures["dropped"] == "none"
    assert 0 < figures["latency_ms"]["p50"] <= figures["latency_ms"]["p99"]


def test_with_a_live_view_the_bridge_streams_the_arm_and_the_rig_in_3d(tmp_path):
    import sys
    import threading
    import time
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from foxglove_client import watch

    from mimir.ros2_bridge import LIVE_TOPICS
    from mimir.session import live_view

    live = live_view(0, LIVE_TOPICS)
    made = Bridge(sim_rig(), live=live)
    got, ready = [], threading.Event()
    client = threading.Thread(target=watch, args=(live.port, "/scene3d", got, ready), daemon=True)
    try:
        client.start()
        assert ready.wait(20)
        time.sleep(0.5)
        for _ in range(100):
            made.tick()
            time.sleep(0.01)
            if len(got) >= 3:
                break
        client.join(20)
    finally:
        made.rig.close()
        made.close()
    assert len(got) == 3 and {e["id"] for e in got[-1][2]["entities"]} == {"arm", "lever"}
