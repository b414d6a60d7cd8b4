"""The rig described once: model files, kinematics, the task contract, configuration files, shared
types and errors. Imports nothing else of Mimir."""

from models.types import (
           AGENT_LEVER_SOURCES,
           Agent,
           Arm,
           ArmState,
           Command,
           CommandSource,
           LeverReading,
           LeverSource,
           SimulatedArm,
)

__all__ = ["AGENT_LEVER_SOURCES", "Agent", "Arm", "ArmState", "Command", "CommandSource", "LeverReading",
           "LeverSource", "SimulatedArm"]
