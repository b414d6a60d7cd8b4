"""The LeverPull environment as training and evaluation make it: the simulated rig (sim), its lever
source (the vision source from mimir.sim_vision) and, when asked, the agent's safety filter
(safety.wrapper) around it. Importing this module registers it with gymnasium as
`mimir/LeverPull-v0`; a policy's JSON names this module so `mimir eval` can make its env again.
"""

from __future__ import annotations

import gymnasium

from models import LeverSource
from models.errors import InvalidValue
from sim.lever_pull import LeverPullConfig, LeverPullEnv, read_toml

ENV_ID = "mimir/LeverPull-v0"


def make_lever_pull(config: LeverPullConfig | None = None, render_mode: str | None = None,
                    safety_filter: bool = False, **options) -> gymnasium.Env:
    """LeverPull with `options` over `config`; `safety_filter`: every action through the agent's filter."""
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
    env = LeverPullEnv(config, render_mode=render_mode, sensor=sensor)
    if safety_filter:
        from safety.wrapper import SafetyFilterWrapper  # Drake: only this option needs it

        env = SafetyFilterWrapper(env)
    return env


def options_from_toml(path) -> dict:
    """`make_lever_pull`'s keyword arguments from a TOML file's [lever_pull] table: the env's config,
    and `safety_filter` (how the application composes the env) when the table says."""
    table = read_toml(path).get("lever_pull", {})
    if not isinstance(table, dict):
        raise InvalidValue(f"{path}: [lever_pull] must be a table of LeverPull options, got {table!r}")
    table, options = dict(table), {}
    if "safety_filter" in table:
        options["safety_filter"] = table.pop("safety_filter")
    return {"config": LeverPullConfig.from_table(table, str(path)), **options}


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point=make_lever_pull)
