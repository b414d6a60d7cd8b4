"""The operator's requests as a joint `Command`, so one filter serves them all (the agent's actions
become commands through the task contract, models.task). AI control's retreat moves the same way.

The operator's task-space rates (thesis Table 4.2: r, beta, z, tilt) become joint increments through
the kinematics (FABRIK inverse kinematics of the moved tool pose).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from models import Command, CommandSource, omx


@dataclass(frozen=True)
class OperatorRates:
    """Task-space rates: radius (m/s), bearing beta (rad/s), height z (m/s), tilt (rad/s, down +)."""

    radius: float = 0.0
    bearing: float = 0.0
    height: float = 0.0
    tilt: float = 0.0


# thesis Table 4.2, the fast states; height: up to 0.035 m per 0.6 s path time (FACTS §5, §7)
FASTEST = OperatorRates(radius=0.0833, bearing=math.radians(19.10), height=0.035 / 0.6, tilt=math.radians(14.32))


def operator_command(q: np.ndarray, rates: OperatorRates, gripper: float, duration: float) -> Command:
    """The joint increments that move the tool by `rates * duration` in (r, beta, z, tilt).

    Raises omx.UnreachableError when the moved pose is out of reach or beyond the joint limits, or
    when reaching it takes a joint faster than the servos go (the pose lies on another branch of
    the kinematics, as when the radius would pass through joint 1's axis)."""
    q = np.asarray(q, dtype=float)
    tool = omx.forward_kinematics(q)[:3, 3]
    radius = math.hypot(tool[0] - omx.BASE_X, tool[1]) + rates.radius * duration
    if radius <= 0:
        raise omx.UnreachableError(f"the radius would pass through joint 1's axis ({radius:.3f} m)")
    bearing = float(q[0]) + rates.bearing * duration
    target = np.array([omx.BASE_X + radius * math.cos(bearing), radius * math.sin(bearing),
                       tool[2] + rates.height * duration])
    solved = omx.inverse_kinematics(target, omx.tool_pitch(q) + rates.tilt * duration, seed=q)
    fastest = float(np.max(np.abs(solved - q))) / duration
    if fastest > omx.SERVO_SPEED:
        raise omx.UnreachableError(f"the moved pose needs a joint at {fastest:.1f} rad/s, beyond the servos' "
                                   f"{omx.SERVO_SPEED} rad/s")
    return Command(dq=solved - q, gripper=gripper, source=CommandSource.OPERATOR, duration=duration)
