"""The rig described once: model files, kinematics, shared types. Imports nothing else of Mimir."""

from models.types import AGENT_LEVER_SOURCES, Arm, ArmState, Command, CommandSource, LeverReading, LeverSource

__all__ = ["AGENT_LEVER_SOURCES", "Arm", "ArmState", "Command", "CommandSource", "LeverReading", "LeverSource"]
