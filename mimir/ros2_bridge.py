"""`mimir ros2 bridge`: the safety filter between any ROS 2 command source and the arm.

Publishes, every control period: `/joint_states` (sensor_msgs/JointState, `joint1`-`joint4` and
`gripper` as ROBOTIS names them), `/mimir/lever_angle` (std_msgs/Float64, rad) and `/mimir/safety`
(std_msgs/String of JSON: intervened, clearance, closest pair, backup, dropped commands). Takes
`/mimir/joint_command` (trajectory_msgs/JointTrajectory with those names, any order or a subset: the
first point's positions are the target, its `time_from_start` the time to get there) and passes every
step toward it through the safety filter before the arm. A command stamped more than MAX_AGE ago (an
unstamped one is taken as it arrives), or malformed (unknown or repeated names, a NaN, lengths that
differ, no point, a time to get there outside 0-30 s), is dropped and counted;
the arm holds until a good one comes. Needs the `ros2` extra (ROS 2 Kilted's rclpy as wheels).
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from hmi import scene3d
from hmi.runlog import arm_message, encode
from models import Command, CommandSource, omx, task
from safety.filter import SafetyFilter

JOINT_NAMES = ("joint1", "joint2", "joint3", "joint4")
GRIPPER_NAME = "gripper"
MAX_AGE = 0.2  # s: a command stamped longer ago than this is stale
LIVE_TOPICS = ("/arm", scene3d.TOPIC)  # what the bridge streams to a live view: the arm, the rig in 3D
CALLBACKS_A_TICK = 10  # messages taken a control period, at most (the subscription keeps 10)
COMMAND_TOPIC, STATE_TOPIC, LEVER_TOPIC, SAFETY_TOPIC = ("/mimir/joint_command", "/joint_states",
                                                         "/mimir/lever_angle", "/mimir/safety")


@dataclass
class Goal:
    """Where the last good command sends the arm, and by when (bridge clock, s)."""

    joints: dict[int, float]  # joint index: angle (rad)
    gripper: float | None
    arrive_by: float
    stamped: float | None  # the command's stamp (ROS time, s), for its latency to the arm


def check_trajectory(message) -> tuple[Goal | None, str | None]:
    """(the goal, None) of a JointTrajectory, or (None, why it is refused). The goal's times are
    relative (arrive_by: time_from_start)."""
    names = list(message.joint_names)
    if not message.points:
        return None, "no point"
    point = message.points[0]
    positions = list(point.positions)
    if len(positions) != len(names) or not names:
        return None, "lengths"
    if len(set(names)) != len(names) or not set(names) <= {*JOINT_NAMES, GRIPPER_NAME}:
        return None, "names"
    if not all(math.isfinite(p) for p in positions):
        return None, "not finite"
    within = point.time_from_start.sec + point.time_from_start.nanosec * 1e-9
    if not 0.0 <= within <= 30.0:
        return None, "duration"
    joints = {JOINT_NAMES.index(n): p for n, p in zip(names, positions) if n in JOINT_NAMES}
    gripper = next((p for n, p in zip(names, positions) if n == GRIPPER_NAME), None)
    stamp = message.header.stamp.sec + message.header.stamp.nanosec * 1e-9
    return Goal(joints, gripper, within, stamp or None), None


class Bridge:
    """A rig (mimir.rigs.Rig) behind the filter, on a ROS 2 node; `tick()` is one control period."""

    def __init__(self, rig, period: float = task.CONTROL_PERIOD, node_name: str = "mimir_bridge", live=None):
        """`live`: a live view (hmi.live.LiveView) the arm, the filter's report and the rig in 3D go to
        as well, on the run log's topics."""
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64, String
        from trajectory_msgs.msg import JointTrajectory

        if not rclpy.ok():
            rclpy.init()
        self.rig, self.period = rig, period
        self.filter = SafetyFilter(lever_base_x=rig.lever_x, workspace=rig.workspace)
        self.node = rclpy.create_node(node_name)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self._messages = {"state": JointState, "float": Float64, "string": String}
        self.state_pub = self.node.create_publisher(JointState, STATE_TOPIC, 10)
        self.lever_pub = self.node.create_publisher(Float64, LEVER_TOPIC, 10)
        self.safety_pub = self.node.create_publisher(String, SAFETY_TOPIC, 10)
        self.node.create_subscription(JointTrajectory, COMMAND_TOPIC, self._on_command, 10)
        self.live = live
        if live is not None:
            live.log(scene3d.TOPIC, encode(scene3d.obstacles_update(rig.workspace)), 0)
        self.goal: Goal | None = None
        self.dropped: Counter = Counter()
        self.accepted = 0
        self.latencies: list[float] = []  # s from a command's stamp to the arm's first step toward it
        self._fresh = False

    def _now(self) -> float:
        return self.node.get_clock().now().nanoseconds * 1e-9

    def _on_command(self, message) -> None:
        goal, why = check_trajectory(message)
        if goal is not None and goal.stamped is not None and self._now() - goal.stamped > MAX_AGE:
            goal, why = None, "stale"
        if goal is None:
            self.dropped[why] += 1
            return
        goal.arrive_by += self.rig.clock()
        self.goal, self._fresh = goal, True
        self.accepted += 1

    def tick(self) -> None:
        """Take what came, one filtered step toward the goal (or a hold), publish, wait out the period."""
        for _ in range(CALLBACKS_A_TICK):  # spin_once takes one message at most; commands may come faster than ticks
            self.executor.spin_once(timeout_sec=0.0)
        state = self.rig.arm.state()
        reading = self.rig.read_lever()
        if reading is not None:
            self.filter.set_lever(reading)
        setpoint = self.filter.setpoint if self.filter.setpoint is not None else state.q
        target, gripper = setpoint.copy(), state.gripper
        if self.goal is not None:
            for joint, angle in self.goal.joints.items():
                target[joint] = angle
            gripper = self.goal.gripper if self.goal.gripper is not None else gripper
        left = max(self.goal.arrive_by - self.rig.clock(), self.period) if self.goal is not None else self.period
        step = (target - setpoint) * min(1.0, self.period / left)
        safe, report = self.filter.filter(state, Command(step, float(np.clip(gripper, *omx.GRIPPER_RANGE)),
                                                         CommandSource.OPERATOR, self.period))
        self.rig.arm.move(np.clip(safe.setpoint, omx.LOWER, omx.UPPER), self.period)
        self.rig.arm.grip(safe.gripper)
        if self._fresh and self.goal.stamped is not None:
            self.latencies.append(self._now() - self.goal.stamped)
        self._fresh = False
        self._publish(state, reading, report)
        self.rig.wait(self.period)

    def _publish(self, state, reading, report) -> None:
        joints = self._messages["state"]()
        joints.header.stamp = self.node.get_clock().now().to_msg()
        joints.name = [*JOINT_NAMES, GRIPPER_NAME]
        joints.position = [*map(float, state.q), float(state.gripper)]
        joints.velocity = [*map(float, state.dq), 0.0]
        self.state_pub.publish(joints)
        if reading is not None:
            self.lever_pub.publish(self._messages["float"](data=float(reading.angle)))
        clearance = None if math.isinf(report.min_clearance) else report.min_clearance
        safety = {"intervened": report.intervened, "clearance_m": clearance, "closest_pair": report.closest_pair,
                  "backup": report.backup_used, "dropped": dict(self.dropped), "accepted": self.accepted}
        self.safety_pub.publish(self._messages["string"](data=json.dumps(safety)))
        if self.live is not None:
            stamp = int(round(self.rig.clock() * 1e9))
            self.live.log("/arm", encode(arm_message(state, omx.forward_kinematics(state.q)[:3, 3])), stamp)
            self.live.log(scene3d.TOPIC, encode(scene3d.rig_update(
                state.q, reading.position if reading else None, reading.angle if reading else None, stamp)), stamp)

    def run(self, seconds: float | None = None) -> None:
        """Tick until `seconds` have passed (None: until Ctrl-C); the simulated rig kept to the wall
        clock, as ROS 2's time is."""
        from mimir.rigs import Pacer

        pace = Pacer() if self.rig.simulated is not None else None
        began = time.monotonic()
        while seconds is None or time.monotonic() - began < seconds:
            self.tick()
            if pace:
                pace(self.period)

    def close(self) -> None:
        import rclpy

        try:
            self.rig.arm.stop()
        finally:
            if self.live is not None:
                self.live.close()
            self.executor.remove_node(self.node)
            self.node.destroy_node()
            if rclpy.ok():
                rclpy.shutdown()
