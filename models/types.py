"""The few types every package speaks (shared/DESIGN.md, "The few types everyone speaks")."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class ArmState:
    """Joint positions q (rad) and velocities (rad/s) of joints 1-4, gripper opening, time.

    `gripper` is the finger position of the ROBOTIS gripper joint in metres:
    -0.010 is fully closed, 0.019 fully open (each finger moves by this much).
    """

    q: np.ndarray
    dq: np.ndarray
    gripper: float
    timestamp: float


class Arm(Protocol):
    """What `sim` and `rig` implement; nothing else talks to motors."""

    def state(self) -> ArmState: ...

    def move(self, q_target: np.ndarray, duration: float) -> None:
        """Start moving joints 1-4 to `q_target` (rad), arriving after `duration` s."""

    def grip(self, width: float) -> None:
        """Move the gripper fingers to `width` (finger position, m)."""

    def stop(self) -> None:
        """Hold the present position."""

    def close(self) -> None: ...


class SimulatedArm(Arm, Protocol):
    """An arm in a simulator, which knows what no real rig can tell."""

    model: object  # the MuJoCo model it simulates, which a planner (the scripted expert) plans on

    def lever_angle(self) -> float:
        """The lever's true angle (rad)."""

    def collisions(self) -> list:
        """The arm's parts touching what they may not, now."""


class Agent(Protocol):
    """What acts on the task's observations: a trained policy, the scripted expert, a benchmark's
    stream. `reset(observation)` as an episode (or AI control's run) starts, `act(observation)` each
    step, and `applied(action)` with the action a safety filter let through in its place: an agent
    that keeps its own idea of the joint targets follows it, one that does not ignores it."""

    def reset(self, observation: dict) -> None: ...

    def act(self, observation: dict) -> np.ndarray: ...

    def applied(self, action: np.ndarray) -> None: ...


class LeverSource(str, enum.Enum):
    MEASURED = "measured"
    ESTIMATED = "estimated"
    VISION = "vision"  # the fixed lever camera
    EE_VISION = "ee_vision"  # the end-effector camera alone (the thesis's)
    GROUND_TRUTH = "ground_truth"


# what an agent may see the lever by (LeverPull's lever_source); ground truth is for judging only
AGENT_LEVER_SOURCES = (LeverSource.MEASURED.value, LeverSource.ESTIMATED.value, LeverSource.VISION.value,
                       LeverSource.EE_VISION.value)


@dataclass(frozen=True)
class LeverReading:
    """The lever angle (rad, negative when pointing away from the arm), hinge position (m, world),
    who says so, when, and how far the angle may be off (rad, 0 for the potentiometer: half a count
    moves the handle's tip 0.2 mm)."""

    angle: float
    position: np.ndarray
    source: LeverSource
    timestamp: float
    uncertainty: float = 0.0

    def age(self, now: float) -> float:
        return now - self.timestamp


class CommandSource(str, enum.Enum):
    OPERATOR = "operator"
    AGENT = "agent"
    EXPERT = "expert"


@dataclass(frozen=True)
class Command:
    """The desired joint motion over the next control step. A command the safety filter let
    through carries the set point it certified (q_0 + dq): that is what the arm is sent."""

    dq: np.ndarray
    gripper: float
    source: CommandSource
    duration: float
    setpoint: np.ndarray | None = None
