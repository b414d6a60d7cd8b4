"""The LeverPull environment as training and evaluation make it: the simulated rig (sim), its lever
source (the vision source from mimir.sim_vision) and, when asked, the agent's safety filter
(safety.wrapper) around it. Importing this module registers it with gymnasium as
`mimir/LeverPull-v0`; a policy's JSON names this module so `mimir eval` can make its env again.
"""

from __future__ import annotations

import gymnasium

from mimir.recipe import ENV_ID
from models import LeverSource
from models.errors import InvalidValue
from models.workspace import Workspace
from sim.lever_pull import LeverPullConfig, LeverPullEnv


def make_lever_pull(config: LeverPullConfig | None = None, render_mode: str | None = None,
                    safety_filter: bool = False, workspace: Workspace | None = None, **options) -> gymnasium.Env:
    """LeverPull with `options` over `config`; `safety_filter`: every action through the agent's filter;
    `workspace`: the obstacles, instead of the config's scene file's."""
    if not isinstance(safety_filter, bool):
        raise InvalidValue(f"safety_filter must be true or false, got {safety_filter!r}")
    config = (config or LeverPullConfig()).with_overrides(**options)
    sensor = None
    if config.lever_source == LeverSource.VISION.value:
        from mimir.sim_vision import LeverCameraLever  # OpenCV's ArUco and rendering: only the cameras need them

        sensor = LeverCameraLever()
    elif config.lever_source == LeverSource.EE_VISION.value:
        from mimir.sim_vision import VisionLever

        sensor = VisionLever()
    env = LeverPullEnv(config, render_mode=render_mode, sensor=sensor, workspace=workspace)
    if safety_filter:
        from safety.wrapper import SafetyFilterWrapper  # Drake: only this option needs it

        env = SafetyFilterWrapper(env)
    return env


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point=make_lever_pull)
