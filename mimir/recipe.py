"""Training recipes: a TOML file with `[lever_pull]` env options, `[her]` settings (agent.config.HerConfig)
and `[training]` (env, env_module, expert), read here for `mimir train`, `mimir sweep`, `mimir bench
agent` and `mimir bench expert` alike. `models/policies/lever_pull.toml` is one.
"""

from __future__ import annotations

from pathlib import Path

from models.config import from_table, read_toml, to_toml
from models.errors import InvalidValue

ENV_ID = "mimir/LeverPull-v0"
ENV_MODULE = "mimir.envs"  # registers ENV_ID
TRAINING_DEFAULTS = {"env": ENV_ID, "env_module": ENV_MODULE, "expert": "sim.expert:ScriptedExpert"}
TABLES = ("lever_pull", "her", "training")


def read_recipe(path: Path | None) -> dict:
    """A recipe's tables ({} without one): lever_pull (env options), her (HerConfig fields), training."""
    if path is None:
        return {}
    recipe = read_toml(path)
    for name, table in recipe.items():
        if name not in TABLES or not isinstance(table, dict):
            raise InvalidValue(f"{path}: [{name}] is not a recipe table; a recipe has [lever_pull], [her] and "
                               f"[training] tables")
    unknown = set(recipe.get("training", {})) - set(TRAINING_DEFAULTS)
    if unknown:
        raise InvalidValue(f"{path}: unknown [training] key(s) {sorted(unknown)}; known: {sorted(TRAINING_DEFAULTS)}")
    return recipe


def training_settings(recipe: dict) -> dict:
    """env, env_module and expert: the defaults with the recipe's [training] over them."""
    return {**TRAINING_DEFAULTS, **recipe.get("training", {})}


def her_config(table: dict, where: str, base=None):
    """HerConfig from a [her] table (over `base`, a HerConfig, when given); `where` names the file or setting."""
    from agent.config import HerConfig

    try:
        return from_table(HerConfig, table, "[her]", base=base)
    except InvalidValue as error:
        raise InvalidValue(f"{where}: {error}") from None


def lever_pull_options(path: Path) -> dict:
    """`mimir.envs.make_lever_pull`'s keyword arguments from a file's [lever_pull] table: the env's
    config, and `safety_filter` (how the application composes the env) when the table says."""
    from sim.lever_pull import LeverPullConfig

    table = read_toml(path).get("lever_pull", {})
    if not isinstance(table, dict):
        raise InvalidValue(f"{path}: [lever_pull] must be a table of LeverPull options, got {table!r}")
    table, options = dict(table), {}
    if "safety_filter" in table:
        options["safety_filter"] = table.pop("safety_filter")
    return {"config": LeverPullConfig.from_table(table, str(path)), **options}


def default_recipe() -> str:
    """A recipe holding every default, as `mimir options` prints it: what each key of a recipe is."""
    from agent.config import HerConfig
    from sim.lever_pull import LeverPullConfig

    heading = ("# every option of a recipe with its default (`mimir train --config FILE`); leave out what you\n"
               "# do not change. [lever_pull]: sim.LeverPullConfig, and safety_filter (every action through the\n"
               "# agent's safety filter first); [her]: agent.config.HerConfig; [training]: what is trained.\n\n")
    training = "[training]\n" + "".join(f"{key} = \"{value}\"\n" for key, value in TRAINING_DEFAULTS.items())
    return (heading + to_toml(LeverPullConfig(), "lever_pull", {"safety_filter": False}) + "\n"
            + to_toml(HerConfig(), "her") + "\n" + training)
