"""`mimir sweep SWEEP.toml --ray [ADDRESS]`: seeds x settings of a training recipe as Ray tasks.

A sweep file names a base recipe (`recipe`, optional: the file `mimir train --config` reads), the
`seeds`, and one `[[settings]]` table per setting: its `name` and `lever_pull` / `her` tables laid
over the recipe's. Each trial (setting, seed) is one Ray task that trains with its own envs, keeping
OUT/NAME-sSEED.pt, .json (with its history), .png and its state folder after every epoch. A trial
whose policy holds all its epochs is done; run the sweep again after an interruption and the done
trials are read back, the others resume from their state (a task whose worker dies is retried by
Ray the same way). The summary: per trial, test success per epoch, and time and env steps to 90 %.
"""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

from mimir.recipe import her_config, read_recipe, training_settings
from models.config import read_toml
from models.errors import InvalidValue

TARGET = 0.9
SETTING_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")  # its trials' files stay inside --out


def read_sweep(path: Path) -> dict:
    sweep = read_toml(path)
    unknown = set(sweep) - {"recipe", "seeds", "settings"}
    if unknown:
        raise InvalidValue(f"{path}: unknown key(s) {sorted(unknown)}; a sweep has recipe, seeds and [[settings]]")
    seeds = sweep.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(type(s) is int and 0 <= s < 2 ** 32 for s in seeds):
        raise InvalidValue(f"{path}: seeds must be a list of whole numbers from 0 to 2^32 - 1, got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise InvalidValue(f"{path}: seeds must differ (two trials of one seed would share their files), got {seeds}")
    settings = sweep.get("settings", [{"name": "recipe"}])
    if not isinstance(settings, list) or not all(isinstance(s, dict) and isinstance(s.get("name"), str) for s in settings):
        raise InvalidValue(f"{path}: each [[settings]] table needs a name")
    names = [s["name"] for s in settings]
    for name in names:
        if not SETTING_NAME.fullmatch(name):
            raise InvalidValue(f"{path}: setting name {name!r} is not a file name's part (letters, digits, - _ . "
                               f"after a letter or digit, at most 64): a trial's files are OUT/NAME-sSEED.*")
    if len(set(names)) != len(names):
        raise InvalidValue(f"{path}: setting names must differ, got {names}")
    recipe_path = sweep.get("recipe")
    recipe = read_recipe(None if recipe_path is None else (path.parent / recipe_path))
    training = training_settings(recipe)
    return {"recipe": recipe, "training": training, "seeds": seeds, "settings": settings}


def trials(sweep: dict) -> list[dict]:
    """Every (setting, seed): its name, HerConfig and env options."""
    made = []
    for setting in sweep["settings"]:
        unknown = set(setting) - {"name", "lever_pull", "her"}
        if unknown:
            raise InvalidValue(f"setting {setting['name']!r}: unknown key(s) {sorted(unknown)}; give lever_pull and her")
        her = {**sweep["recipe"].get("her", {}), **setting.get("her", {})}
        env_kwargs = {**sweep["recipe"].get("lever_pull", {}), **setting.get("lever_pull", {})}
        base = her_config(her, f"setting {setting['name']!r}")
        for seed in sweep["seeds"]:
            made.append({"name": f"{setting['name']}-s{seed}", "config": replace(base, seed=seed), "env_kwargs": env_kwargs})
    return made


def run_trial(trial: dict, training: dict, out: Path) -> dict:
    """One trial, resumed from its state if it has one; its summary. Runs in a Ray task."""
    from agent.policy import policy_files
    from agent.train import TrainOptions, plot_history, train

    policy_path = out / trial["name"]
    weights, meta = policy_files(policy_path)
    if meta.exists():
        history = json.loads(meta.read_text()).get("history", [])
        if len(history) >= trial["config"].epochs:
            return summarise(trial["name"], history)
    state = out / f"{trial['name']}.state"

    def checkpoint(policy, history: list[dict]) -> None:
        policy.save(policy_path)
        plot_history(history, weights.with_suffix(".png"))

    options = TrainOptions(training["env"], trial["config"], trial["env_kwargs"], training["env_module"], state_dir=state,
                           resume=(state / "progress.json").exists(), expert=training["expert"])
    _, history = train(options, on_epoch=checkpoint)
    return summarise(trial["name"], history)


def summarise(name: str, history: list[dict]) -> dict:
    reached = next((h for h in history if h["test_success"] >= TARGET), None)
    return {"trial": name, "test_success": [round(h["test_success"], 3) for h in history],
            "epochs": len(history), "to_90": None if reached is None else
            {"epoch": reached["epoch"], "seconds": round(reached["elapsed"], 1), "env_steps": reached["env_steps"]}}


def run_sweep(path: Path, out: Path, address: str | None = None) -> list[dict]:
    sweep = read_sweep(path)  # a bad file is refused before Ray is even imported
    planned = trials(sweep)
    out.mkdir(parents=True, exist_ok=True)
    import ray

    from agent.ray_rollouts import join_ray

    join_ray(address)
    task = ray.remote(num_cpus=1, max_retries=3)(run_trial)
    results = ray.get([task.remote(trial, sweep["training"], out.resolve()) for trial in planned])
    (out / "summary.json").write_text(json.dumps(results, indent=2) + "\n")
    return results


def format_summary(results: list[dict]) -> str:
    lines = [f"{'trial':<24} epochs  test success per epoch{'':<18} to 90 %"]
    for r in results:
        successes = " ".join(f"{s:.2f}" for s in r["test_success"][-8:])
        reached = "-" if r["to_90"] is None else (f"epoch {r['to_90']['epoch']}, {r['to_90']['seconds']:.0f} s, "
                                                  f"{r['to_90']['env_steps']:,} env steps")
        lines.append(f"{r['trial']:<24} {r['epochs']:>6}  {successes:<40} {reached}")
    return "\n".join(lines)
