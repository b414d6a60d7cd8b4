"""`mimir train`, `mimir eval`, `mimir average`: DDPG + HER on a goal environment, and saved policies."""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import asdict
from pathlib import Path

from mimir.cli.common import add_fields, env_options, given_fields, path, positive_float, positive_int, seed, write_json
from mimir.recipe import ENV_MODULE, TRAINING_DEFAULTS, her_config, read_recipe, training_settings
from models.errors import InvalidValue, UserError

HER_HELP = {"epochs": "training epochs", "cycles": "cycles an epoch", "seed": "the run's seed",
            "demo_episodes": "record N successful episodes of --expert first and learn from them too (DDPG + "
                             "HER + demonstrations, Nair et al. 2018; 0: the thesis's method)",
            "n_step": "rewards the critic's target sums before it bootstraps (1: the thesis's one-step target)",
            "target_updates": "the target networks' updates a cycle, spread over its batches (1: the thesis's, after the last)",
            "average_epochs": "test and save the actor averaged over the last N epochs' ends (0: as it stands)"}


def add_training_options(parser: argparse.ArgumentParser) -> None:
    from agent.config import HerConfig

    parser.add_argument("--config", type=path, dest="recipe",
                        help="a training recipe (TOML: [lever_pull] env options, [her] settings, [training] env, "
                             "env_module, expert); flags override it")
    parser.add_argument("--env", help=f"gymnasium id of a goal environment (default {TRAINING_DEFAULTS['env']})")
    parser.add_argument("--env-module", help=f"module that registers it (default {ENV_MODULE})")
    parser.add_argument("--env-option", action="append", help="KEY=VALUE passed to gymnasium.make (repeat)")
    add_fields(parser, HerConfig, HER_HELP)
    parser.add_argument("--expert", help="MODULE:NAME of the expert for --demo-episodes (default: LeverPull's "
                        "scripted expert)")
    parser.add_argument("--scene", type=path, help="train among this scene file's obstacles (the env option scene)")


def resolve(args: argparse.Namespace) -> argparse.Namespace:
    """The training settings in force: dataclass defaults, then the recipe, then the flags given."""
    from agent.config import HerConfig

    recipe = read_recipe(args.recipe)
    training = training_settings(recipe)
    for name in TRAINING_DEFAULTS:
        if getattr(args, name) is None:
            setattr(args, name, training[name])
    args.her = her_config({**recipe.get("her", {}), **given_fields(args, HerConfig)}, f"{args.recipe or 'the flags'}")
    args.env_kwargs = {**recipe.get("lever_pull", {}), **env_options(args.env_option)}
    if args.scene:
        args.env_kwargs["scene"] = str(args.scene)
    args.recipe_settings = {"file": None if args.recipe is None else str(args.recipe), "env": args.env,
                            "env_module": args.env_module, "env_kwargs": args.env_kwargs, "her": asdict(args.her),
                            "expert": args.expert}
    return args


def _sweep(args: argparse.Namespace) -> int:
    from mimir.sweep import format_summary, run_sweep

    results = run_sweep(args.sweep, args.out, args.ray or None)
    print(format_summary(results))
    print(f"wrote each trial's policy, JSON and PNG in {args.out}, the summary in {args.out / 'summary.json'}")
    write_json(args.json, results)
    return 0


def _train(args: argparse.Namespace) -> int:
    from agent.train import TrainOptions, plot_history, train

    config = resolve(args).her
    budget_s = math.inf if args.minutes is None else 60.0 * args.minutes

    progressed = False  # whether a progress line is open on stderr

    def progress(state: dict) -> None:
        nonlocal progressed
        progressed = True
        success = state.get("test_success")
        print(f"\repoch {state['epoch']:>3}/{config.epochs} cycle {state.get('cycle', config.cycles):>3}/{config.cycles}"
              f"  test success {_figure(success, '.2f')}  reward {_figure(state.get('mean_reward'), '7.3f')}"
              f"  Q {_figure(state.get('mean_q'), '7.2f')}  {state['elapsed']:6.0f} s",
              end="", file=sys.stderr, flush=True)

    def checkpoint(policy, history: list[dict]) -> None:
        policy.meta["recipe"] = args.recipe_settings  # what it came from, flags and file together
        policy.save(args.out)
        if args.keep_epochs:
            policy.save(f"{args.out}.e{history[-1]['epoch']}")

    state_dir = Path(str(args.out) + ".state")
    args.recipe_settings["demos"] = None if args.demos is None else str(args.demos)
    demos = None
    if args.demos is not None:
        from mimir.datasets import read_demonstrations

        demos, left_out = read_demonstrations(args.demos)
        print(f"{len(demos)} demonstrations from {args.demos}" + (f" ({left_out} episodes left out: failed, or "
              f"of another length)" if left_out else ""), file=sys.stderr, flush=True)
    elif config.demo_episodes:  # minutes of expert episodes before the first cycle: say so
        print(f"recording {config.demo_episodes} demonstrations of {args.expert} ...", file=sys.stderr, flush=True)
    options = TrainOptions(args.env, config, args.env_kwargs, args.env_module, state_dir=state_dir, resume=args.resume,
                           expert=args.expert, demonstrations=demos, until=args.until, budget_s=budget_s,
                           env_steps=args.env_steps, ray_workers=args.workers if args.ray is not None else 0,
                           ray_address=args.ray or None)
    try:
        policy, history = train(options, progress, checkpoint)
    except (KeyboardInterrupt, UserError):
        if progressed:  # end the progress line: the interrupt's or the error's own line follows
            print(file=sys.stderr)
        raise
    if progressed:
        print(file=sys.stderr)
    policy.meta["recipe"] = args.recipe_settings
    weights, meta = policy.save(args.out)
    plot = weights.with_suffix(".png")
    plot_history(history, plot)
    print(f"trained {len(history)} epochs in {history[-1]['elapsed']:.0f} s; final test success "
          f"{history[-1]['test_success']:.2f}; wrote {weights}, {meta}, {plot}")
    return 0


def _figure(value, spec: str) -> str:
    """A progress figure, or '-' before there is one (no test epoch yet)."""
    if value is None or not math.isfinite(value):
        return "-".rjust(int(spec.split(".")[0] or 1))
    return format(value, spec)


def _average(args: argparse.Namespace) -> int:
    from agent.policy import Policy, average

    weights, meta = average([Policy.load(path) for path in args.policies]).save(args.out)
    print(f"averaged {len(args.policies)} policies into {weights}, {meta}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    from agent.evaluation import evaluate
    from agent.policy import Policy

    policy = Policy.load(args.policy)
    overrides = env_options(args.env_option)
    if args.lever_source:
        overrides["lever_source"] = args.lever_source
    if args.scene:
        overrides["scene"] = str(args.scene)
    result = evaluate(policy, args.episodes, args.seed, overrides, args.env_module, args.workers)
    low, high = result["ci95"]
    print(f"{result['env_id']}: success {result['successes']}/{result['episodes']} = {result['success_rate']:.3f} "
          f"(95 % Wilson interval {low:.3f}-{high:.3f})")
    write_json(args.json, result)
    return 0


def _options(args: argparse.Namespace) -> int:
    from mimir.recipe import default_recipe

    print(default_recipe(), end="")
    return 0


def _new_dataset_folder(out: Path) -> None:
    """Refuse a dataset's folder that holds something already: a dataset is written whole, not into another."""
    if out.exists() and any(out.iterdir()):
        raise InvalidValue(f"{out} is not empty: give --out a new folder for the dataset")


def _record(args: argparse.Namespace) -> int:
    from mimir.datasets import record

    _new_dataset_folder(args.out)
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        raise InvalidValue("mimir record writes parquet through pyarrow: install the lerobot extra "
                           "(pip install -e '.[lerobot]')") from None
    env_kwargs = {"scene": str(args.scene)} if args.scene else {}
    if args.lever_source:
        env_kwargs["lever_source"] = args.lever_source

    def progress(done: int) -> None:
        print(f"\repisode {done}/{args.episodes}", end="", file=sys.stderr, flush=True)

    figures = record(args.out, args.episodes, args.agent, args.policy, args.seed, env_kwargs, progress, args.video)
    print(file=sys.stderr)
    print(f"wrote a LeRobot v3.0 dataset of {figures['episodes']} episodes ({figures['frames']} frames, "
          f"{figures['successes']} at their goal) by the {args.agent} in {args.out}"
          + (f", the lever camera's frames in {figures['video']}" if figures["video"] else ""))
    return 0


def _export(args: argparse.Namespace) -> int:
    from mimir.datasets import export_logs

    _new_dataset_folder(args.out)
    for log in args.logs:
        if not log.is_file():
            raise InvalidValue(f"no run log {log}; give the run.mcap files of sessions")
    figures = export_logs(args.logs, args.out)
    print(f"wrote a LeRobot v3.0 dataset of {figures['episodes']} runs ({figures['frames']} frames) in {args.out}")
    return 0


def add_commands(commands) -> None:
    from models import AGENT_LEVER_SOURCES

    options_cmd = commands.add_parser("options", help="print a recipe holding every LeverPull option and HER "
                                                      "setting with its default")
    options_cmd.set_defaults(run=_options)

    record_cmd = commands.add_parser("record", help="LeverPull episodes through the filter as a LeRobot dataset")
    record_cmd.add_argument("--agent", choices=("expert", "policy"), default="expert")
    record_cmd.add_argument("--policy", type=path, help="with --agent policy: a saved policy (default: the shipped one)")
    record_cmd.add_argument("--episodes", type=positive_int, default=100)
    record_cmd.add_argument("--out", type=path, required=True, help="the dataset's folder (new, or empty)")
    record_cmd.add_argument("--scene", type=path, help="among this scene file's obstacles")
    record_cmd.add_argument("--lever-source", choices=("measured", "estimated"), help="what the agent sees the lever by")
    record_cmd.add_argument("--seed", type=seed, default=0, help="episode i starts from seed + i")
    record_cmd.add_argument("--video", action="store_true", help="the lever camera's frames too, as an MPEG-4 video")
    record_cmd.set_defaults(run=_record)

    export_cmd = commands.add_parser("export", help="run logs in another format")
    formats = export_cmd.add_subparsers(dest="format", required=True)
    lerobot_cmd = formats.add_parser("lerobot", help="run logs as a LeRobot v3.0 dataset, a log an episode")
    lerobot_cmd.add_argument("logs", nargs="+", type=path, help="run logs (run.mcap)")
    lerobot_cmd.add_argument("--out", type=path, required=True, help="the dataset's folder (new, or empty)")
    lerobot_cmd.set_defaults(run=_export)

    train_cmd = commands.add_parser("train", help="train DDPG + HER on a goal environment")
    add_training_options(train_cmd)
    train_cmd.add_argument("--demos", type=path, metavar="DIR", help="demonstrations from a LeRobot dataset `mimir "
                           "record` wrote (its successful episodes), instead of the expert's --demo-episodes")
    train_cmd.add_argument("--out", type=path, default=Path("runs/policy"), help="policy path, without suffix")
    train_cmd.add_argument("--keep-epochs", action="store_true",
                           help="keep every epoch's policy as OUT.eN too (for mimir average)")
    train_cmd.add_argument("--until", type=float, metavar="RATE",
                           help="stop after the first epoch whose test success reaches RATE (e.g. 0.97)")
    train_cmd.add_argument("--minutes", type=positive_float,
                           help="wall-clock budget: stop after the first epoch that ends past it")
    train_cmd.add_argument("--env-steps", type=positive_int, metavar="N",
                           help="env-step budget: stop after the first epoch that reaches N training env steps")
    train_cmd.add_argument("--resume", action="store_true",
                           help="continue the run saved in OUT.state (to --epochs in all)")
    train_cmd.add_argument("--ray", nargs="?", const="", metavar="ADDRESS",
                           help="run the episodes on Ray workers: on the cluster at ADDRESS (e.g. 10.0.0.5:6379, or "
                                "auto for the one this machine has joined), or without it on a new local one")
    train_cmd.add_argument("--workers", type=positive_int, default=2,
                           help="Ray rollout workers (with --ray); episodes_per_cycle and test_episodes must be multiples")
    train_cmd.set_defaults(run=_train)

    sweep_cmd = commands.add_parser("sweep", help="seeds x settings of a training recipe as Ray tasks, resumable")
    sweep_cmd.add_argument("sweep", type=path, help="the sweep file (TOML: recipe, seeds, [[settings]]; see mimir/sweep.py)")
    sweep_cmd.add_argument("--ray", nargs="?", const="", metavar="ADDRESS",
                           help="the Ray cluster's address (default: a new local one)")
    sweep_cmd.add_argument("--out", type=path, default=Path("runs/sweep"), help="where each trial's files go")
    sweep_cmd.add_argument("--json", type=path, help="write the summary here too")
    sweep_cmd.set_defaults(run=_sweep)

    average_cmd = commands.add_parser("average", help="one policy from the mean weights of a run's epoch checkpoints")
    average_cmd.add_argument("policies", nargs="+", type=path, help="saved policies of one run (e.g. OUT.e90 ... OUT.e100)")
    average_cmd.add_argument("--out", type=path, required=True, help="where to save the average, without suffix")
    average_cmd.set_defaults(run=_average)

    eval_cmd = commands.add_parser("eval", help="success rate of a saved policy on its environment")
    eval_cmd.add_argument("--policy", type=path, required=True)
    eval_cmd.add_argument("--episodes", type=positive_int, default=100)
    eval_cmd.add_argument("--lever-source", choices=AGENT_LEVER_SOURCES)
    eval_cmd.add_argument("--scene", type=path, help="evaluate among this scene file's obstacles")
    eval_cmd.add_argument("--env-module", default=ENV_MODULE,
                          help=f"module that registers the policy's environment (default {ENV_MODULE}; the policy's "
                               f"own file is never asked which module to import)")
    eval_cmd.add_argument("--env-option", action="append", help="KEY=VALUE overriding the recorded options")
    eval_cmd.add_argument("--seed", type=seed, default=0, help="episode i starts from seed + i")
    eval_cmd.add_argument("--workers", type=positive_int, default=1,
                          help="processes sharing the episodes (the same figure however many)")
    eval_cmd.add_argument("--json", type=path)
    eval_cmd.set_defaults(run=_eval)
