"""The simulated rig: MuJoCo arm and lever behind the `Arm` interface, the LeverPull environment
(its lever source handed in) and the scripted expert. The application (mimir.envs) registers the
environment with gymnasium as `mimir/LeverPull-v0`, composed with its sensing and safety filter."""

from sim.arm import Contact, SimArm
from sim.lever_pull import LeverPullConfig, LeverPullEnv
from sim.lever_sources import EstimatedLever, EstimateNoise, LeverSensor, MeasuredLever

__all__ = ["Contact", "EstimateNoise", "EstimatedLever", "LeverPullConfig", "LeverPullEnv", "LeverSensor",
           "MeasuredLever", "SimArm"]
