"""`mimir bench ...`: the benchmarks, each printing a table and, with --json, writing its figures."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from mimir.cli.common import count, finite_float, path, positive_int, seed, write_json
from mimir.cli.learn import add_training_options, resolve
from mimir.session import AGENTS
from models import AGENT_LEVER_SOURCES
from models.errors import InvalidValue


def _sim(args: argparse.Namespace) -> int:
    from mimir.bench.sim import benchmark, format_table, home_starts, kinematics_agreement

    figures = benchmark(steps=args.steps, seed=args.seed, repeats=args.repeats)
    figures["kinematics"] = kinematics_agreement(args.configurations, seed=args.seed)
    figures["home_starts"] = home_starts(args.starts, seed=args.seed)
    print(format_table(figures))
    write_json(args.json, figures)
    return 0


def _hmi(args: argparse.Namespace) -> int:
    from mimir.bench.hmi import benchmark, format_table

    if args.landmarks is not None:
        return _hand_model(args)
    if args.intervals is not None:
        from mimir.bench.hmi import command_intervals, format_intervals

        figures = command_intervals(args.intervals, args.slow_ms, args.run_dir)
        print(format_intervals(figures))
        write_json(args.json, figures)
        return 0
    if args.photos is not None:
        from mimir.bench.hmi import photo_tracking

        figures = photo_tracking(args.photos)
        print(f"hands found in {figures['photos']} photos: {figures['found_still']} as stills, "
              f"{figures['found_video']} as one video stream")
        write_json(args.json, figures)
        return 0

    figures = benchmark(frames=args.frames, seed=args.seed, agent=args.agent, run_dir=args.run_dir)
    print(format_table(figures))
    write_json(args.json, figures)
    return 0


def _hand_model(args: argparse.Namespace) -> int:
    """The finger states and gestures on a landmark file, by each finger rule (no camera, no timing)."""
    from hmi.hand import Thresholds
    from mimir.bench.hmi import format_landmark_table, landmark_accuracy, read_landmark_records

    records = read_landmark_records(args.landmarks)
    rules = [landmark_accuracy(records, Thresholds(rule=rule)) for rule in ("world", "image")]
    figures = {"landmarks": str(args.landmarks), "records": len(records), "found": rules[0]["found"],
               "found_rate": rules[0]["found_rate"], "rules": rules}
    print(format_landmark_table(figures))
    write_json(args.json, figures)
    return 0


def _handover(args: argparse.Namespace) -> int:
    from mimir.bench.hmi import handover

    if args.scene and args.scenes:
        raise InvalidValue("give --scene FILE or --scenes, not both")
    figures = handover(poses=args.poses, seed=args.seed, agent=args.agent, run_dir=args.run_dir, policy=args.policy,
                       scenes=args.scenes, scene=args.scene, variation=args.variation)
    for i, r in enumerate(figures["results"]):
        handed = "" if r["handed_back_after_s"] is None else f", handed back {r['handed_back_after_s']:.2f} s after held"
        print(f"pose {i}: q {r['q']}, goal {math.degrees(r['goal']):+.1f} deg: "
              f"{'SUCCESS' if r['success'] else 'FAILED (' + r['phase'] + ')'}, final error "
              f"{r['final_error_deg']:.2f} deg, collision ticks {r['collision_ticks']}{handed}")
    print(f"{figures['successes']}/{figures['poses']} hand-overs succeeded ({figures['agent']}); "
          f"collision ticks {figures['collision_ticks']}; run logs in {figures['run_logs']}")
    write_json(args.json, figures)
    return 0


def _vision(args: argparse.Namespace) -> int:
    from mimir.bench.vision import (
        benchmark,
        format_in_loop,
        format_table,
        format_tracking,
        in_loop,
        lever_camera_benchmark,
        plot,
        tracking_benchmark,
    )

    cameras = ("lever", "ee") if args.camera == "both" else (args.camera,)
    figures = {}
    for camera in cameras:
        run = lever_camera_benchmark if camera == "lever" else benchmark
        figures[f"{camera}_camera"] = run(frames=args.frames, seed=args.seed)
        print(format_table(figures[f"{camera}_camera"], camera))
        if camera == "lever":
            figures["lever_camera_following"] = tracking_benchmark(frames=args.frames, seed=args.seed)
            print(format_tracking(figures["lever_camera_following"]))
    if args.in_loop:
        figures["in_loop"] = {}
        for camera in cameras:
            source = "vision" if camera == "lever" else "ee_vision"
            figures["in_loop"][source] = in_loop(args.in_loop, seed=args.seed, source=source, policy=args.policy)
            print(format_in_loop(figures["in_loop"][source]))
    fitted = figures[f"{cameras[0]}_camera"]
    if args.png:
        plot(fitted, args.png)
        print(f"wrote {args.png}")
    if args.write_config:
        fit = fitted["estimate_noise_fit"]
        args.write_config.parent.mkdir(parents=True, exist_ok=True)
        heading = f"# LeverPull's `estimated` lever source fitted by `mimir bench vision` ({cameras[0]} camera)\n"
        args.write_config.write_text(heading + "[lever_pull.estimate]\n" + "".join(f"{k} = {v:.6f}\n" for k, v in fit.items()))
        print(f"wrote {args.write_config} (use it with --config)")
    write_json(args.json, figures)
    return 0


def _ray(args: argparse.Namespace) -> int:
    from mimir.bench.ray import benchmark, format_table

    figures = benchmark(cycles=args.cycles, episode_steps=args.episode_steps, seed=args.seed)
    print(format_table(figures))
    write_json(args.json, figures)
    return 0


def _slow_ms(text: str) -> float:
    """A delay injected into each camera frame: 0 to 1,000 ms."""
    value = finite_float(text)
    if not 0.0 <= value <= 1000.0:
        raise argparse.ArgumentTypeError(f"must be 0 to 1000 ms, got {text}")
    return value


def _latency_ms(text: str) -> float:
    """A USB adapter's latency timer: 0 (none) to 255 ms, the most an FTDI adapter takes."""
    value = finite_float(text)
    if not 0.0 <= value <= 255.0:
        raise argparse.ArgumentTypeError(f"must be 0 to 255 ms, got {text}")
    return value


def _rig(args: argparse.Namespace) -> int:
    from mimir.bench.rig import benchmark, format_table

    figures = benchmark(cycles=args.cycles, adapter_latency_ms=args.adapter_latency)
    print(format_table(figures))
    write_json(args.json, figures)
    return 0


def _ros2(args: argparse.Namespace) -> int:
    from mimir.bench.ros2 import benchmark, format_table

    figures = benchmark(seconds=args.seconds, rate=args.rate)
    print(format_table(figures))
    write_json(args.json, figures)
    return 0


def _lever_link(args: argparse.Namespace) -> int:
    from mimir.bench.lever_link import benchmark, format_table

    figures = benchmark(flood=args.flood, rate=args.rate, sources=args.sources, seed=args.seed)
    print(format_table(figures))
    write_json(args.json, figures)
    return 0


def _expert(args: argparse.Namespace) -> int:
    from mimir.bench.expert import benchmark
    from mimir.recipe import lever_pull_options
    from sim.lever_pull import LeverPullConfig

    config = lever_pull_options(args.config)["config"] if args.config else LeverPullConfig()
    if args.lever_source:
        config = config.with_overrides(lever_source=args.lever_source)
    if args.scene:
        config = config.with_overrides(scene=str(args.scene))
    goal = None if args.goal_deg is None else math.radians(args.goal_deg)
    figures = benchmark(args.episodes, args.seed, config, goal, args.lever_x, safety_filter=args.safety_filter)
    print(f"success {figures['successes']}/{args.episodes}")
    write_json(args.json, figures)
    return 0 if figures["successes"] == args.episodes else 1


def _bench_scenes(args: argparse.Namespace) -> list | None:
    """The workspaces a bench runs in: --scene's, --scenes random:N drawn from --seed, or None (the rig as it is)."""
    import numpy as np

    from mimir import scenes
    from sim.scenes import random_rig_scene

    if args.scene is not None and args.scenes is not None:
        raise InvalidValue("give --scene FILE or --scenes random:N, not both")
    if args.scene is not None:
        return [scenes.load(args.scene)[0]]
    if args.scenes is None:
        return None
    kind, _, count = args.scenes.partition(":")
    if kind != "random" or not count.isdigit() or not 1 <= int(count) <= 10_000:
        raise InvalidValue(f"--scenes {args.scenes!r} is not random:N with N from 1 to 10000")
    rng = np.random.default_rng(args.seed)
    return [random_rig_scene(rng, i) for i in range(int(count))]


def _robustness(args: argparse.Namespace) -> int:
    from agent.policy import SHIPPED
    from mimir.bench.robustness import benchmark, format_table, plot

    def progress(text: str) -> None:
        print(f"\r{text:<60}", end="", file=sys.stderr, flush=True)

    figures = benchmark(args.policy or SHIPPED, args.episodes, args.seed, args.workers, progress=progress)
    print(file=sys.stderr)
    print(format_table(figures))
    if args.png:
        plot(figures, args.png)
        print(f"wrote {args.png}")
    write_json(args.json, figures)
    return 0


def _safety(args: argparse.Namespace) -> int:
    from agent.policy import SHIPPED
    from mimir.bench.safety import LAGGING_RIG, benchmark, format_table, plot

    def progress(text: str) -> None:
        print(f"\r{text:<60}", end="", file=sys.stderr, flush=True)

    if args.obstacle_cost:
        from mimir.bench.safety import format_cost, obstacle_cost

        figures = obstacle_cost(args.episodes, args.seed, progress=progress)
        print(file=sys.stderr)
        print(format_cost(figures))
        write_json(args.json, figures)
        return 0
    policy = args.policy or (SHIPPED if SHIPPED.with_suffix(".pt").exists() else None)
    figures = benchmark(episodes=args.episodes, seed=args.seed, reference_samples=args.reference_samples,
                        progress=progress, policy=policy, workspaces=_bench_scenes(args),
                        rig=LAGGING_RIG if args.variation else None, **({"solver": args.solver} if args.solver else {}))
    print(file=sys.stderr)
    print(format_table(figures))
    args.png.parent.mkdir(parents=True, exist_ok=True)
    plot(figures, args.png)
    print(f"wrote {args.png}")
    figures.pop("latency_samples_ms")  # drawn above; too many numbers for the JSON
    write_json(args.json, figures)
    return 0


def _agent(args: argparse.Namespace) -> int:
    from mimir.bench.agent import LEARNERS, benchmark, format_table
    budget_s = math.inf if args.minutes is None else 60.0 * args.minutes
    config = resolve(args).her  # the recipe and the flags, resolved into args
    figures = benchmark(args.env, args.env_kwargs, args.env_module, config, args.target,
                        args.expert, progress=lambda line: print(line, file=sys.stderr, flush=True),
                        budget_s=budget_s, learners=LEARNERS if args.learner == "both" else (args.learner,))
    print(format_table(figures))
    write_json(args.json, figures)
    return 0


def add_commands(commands) -> None:
    from mimir.cli.common import positive_float

    bench = commands.add_parser("bench", help="benchmarks that print figures")
    benches = bench.add_subparsers(dest="bench", required=True)

    sim = benches.add_parser("sim", help="env steps/s and the ratio to raw mj_step")
    sim.add_argument("--steps", type=positive_int, default=4000)
    sim.add_argument("--repeats", type=positive_int, default=5,
                     help="env and raw runs taken in turn; each figure is their median")
    sim.add_argument("--configurations", type=positive_int, default=1000,
                     help="random joint configurations for the kinematics agreement")
    sim.add_argument("--starts", type=positive_int, default=1000, help="LeverPull starts from home to place")
    sim.set_defaults(run=_sim)

    hmi = benches.add_parser("hmi", help="per-frame latency from image to filtered command")
    hmi.add_argument("--frames", type=positive_int, default=300)
    hmi.add_argument("--landmarks", type=path, metavar="FILE",
                     help="instead: finger states and gestures on a landmark file (a JSON list as "
                          "shared/testdata/real_hands/landmarks.json), by the world and the image rule")
    hmi.add_argument("--intervals", type=positive_float, metavar="SECONDS",
                     help="instead: the interval between arm commands on the wall clock for SECONDS, the camera "
                          "read in the tick and in a thread of its own")
    hmi.add_argument("--slow-ms", type=_slow_ms, default=0.0,
                     help="with --intervals: MediaPipe slowed by this many ms a frame")
    hmi.add_argument("--photos", type=path, metavar="FOLDER",
                     help="instead: hands found in a folder of photos, as stills and as one video stream")
    hmi.set_defaults(run=_hmi)

    handover = benches.add_parser("handover", help="AI control from random poses an operator leaves")
    handover.add_argument("--poses", type=positive_int, default=20)
    handover.add_argument("--policy", type=path, help="a saved policy for --agent policy (default: the shipped one)")
    handover.add_argument("--scene", type=path, help="every pose among this scene file's obstacles")
    handover.add_argument("--scenes", action="store_true",
                          help="each pose among a random cluttered scene's obstacles, the lever reachable in it")
    handover.add_argument("--variation", action="store_true",
                          help="each pose on a simulated rig of its own unlike the model (sim.variation.WIDE)")
    handover.set_defaults(run=_handover)
    for loop_bench in (hmi, handover):
        loop_bench.add_argument("--agent", choices=AGENTS, default="auto")
        loop_bench.add_argument("--run-dir", type=path, help="where the run logs go (default runs/bench-...-TIME)")

    vision = benches.add_parser("vision", help="each camera's lever estimate against the simulator's truth")
    vision.add_argument("--camera", choices=("lever", "ee", "both"), default="both",
                        help="the fixed lever camera, the end-effector camera, or both (the first is fitted and plotted)")
    vision.add_argument("--frames", type=positive_int, default=300,
                        help="frames per camera (the lever camera: as many again gripped)")
    vision.add_argument("--png", type=path, help="errors against lever angle and camera distance")
    vision.add_argument("--write-config", type=path, help="write the fitted [lever_pull.estimate] table here")
    vision.add_argument("--in-loop", type=count, default=0, metavar="EPISODES",
                        help="also run the scripted expert on each camera's lever source this many episodes")
    vision.add_argument("--policy", type=path,
                        help="with --in-loop: this saved policy instead of the expert, in the env it was trained in")
    vision.set_defaults(run=_vision)

    rig = benches.add_parser("rig", help="the bus cycle through dynamixel-sdk against the bus emulator")
    rig.add_argument("--cycles", type=positive_int, default=500)
    rig.add_argument("--adapter-latency", type=_latency_ms, default=0.0, metavar="MS",
                     help="emulate a USB adapter's latency timer of MS ms (an FTDI adapter's default is 16)")
    rig.set_defaults(run=_rig)

    ros2 = benches.add_parser("ros2", help="command-to-arm latency through the ROS 2 bridge on loopback")
    ros2.add_argument("--seconds", type=positive_float, default=10.0)
    ros2.add_argument("--rate", type=positive_float, default=20.0, help="trajectories a second")
    ros2.set_defaults(run=_ros2)

    lever_link = benches.add_parser("lever-link", help="the sensor's readings taken under a flood of bad datagrams")
    lever_link.add_argument("--flood", type=positive_int, default=100_000, help="bad datagrams sent (default 100,000)")
    lever_link.add_argument("--rate", type=positive_float, default=200.0, help="the sensor's readings a second")
    lever_link.add_argument("--sources", type=positive_int, default=1, help="ports the flood comes from")
    lever_link.set_defaults(run=_lever_link)

    expert = benches.add_parser("expert", help="the scripted expert on LeverPull episodes")
    expert.add_argument("--episodes", type=positive_int, default=10)
    expert.add_argument("--goal-deg", type=float, help="goal lever angle in degrees (default: drawn at random)")
    expert.add_argument("--lever-x", type=float, help="lever base x in metres, within [0.23, 0.28]")
    expert.add_argument("--config", type=path, help="TOML file with a [lever_pull] table (`mimir options` lists its keys)")
    expert.add_argument("--scene", type=path, help="a scene file of obstacles the rig stands among")
    expert.add_argument("--safety-filter", action="store_true", help="every action through the agent's safety filter")
    expert.add_argument("--lever-source", choices=AGENT_LEVER_SOURCES,
                        help="what the expert sees of the lever (default: the config's, measured)")
    expert.set_defaults(run=_expert)

    robustness = benches.add_parser("robustness", help="a policy on rigs that differ from the model (sim.variation)")
    robustness.add_argument("--policy", type=path, help="a saved policy (default: the shipped one)")
    robustness.add_argument("--episodes", type=positive_int, default=50, help="episodes a condition")
    robustness.add_argument("--seed", type=seed, default=0, help="episode i starts from seed + i in every condition")
    robustness.add_argument("--workers", type=positive_int, default=2, help="processes the episodes run in")
    robustness.add_argument("--png", type=path, help="success by condition")
    robustness.add_argument("--json", type=path)
    robustness.set_defaults(run=_robustness)

    safety = benches.add_parser("safety", help="raw against filtered on the expert and adversarial streams")
    safety.add_argument("--episodes", type=positive_int, default=5, help="episodes per scenario and mode")
    safety.add_argument("--reference-samples", type=count, default=10,
                        help="states on which the CasADi reference measures the linearisation gap (0: skip)")
    safety.add_argument("--policy", type=path, help="the policy for the policy scenarios (default: the shipped one)")
    safety.add_argument("--solver", help="the filter's QP solver: daqp (dual active set, the default) or osqp")
    safety.add_argument("--scene", type=path, help="run every stream among this scene file's obstacles")
    safety.add_argument("--variation", action="store_true",
                        help="on a rig whose arm lags: 2 control steps of latency, servo stiffness x0.6")
    safety.add_argument("--obstacle-cost", action="store_true",
                        help="only the filter call against an env step in random scenes of 0, 8 and 32 obstacles")
    safety.add_argument("--scenes", metavar="random:N",
                        help="run every stream in N random cluttered scenes drawn from --seed (--episodes in each)")
    safety.add_argument("--png", type=path, default=Path("runs/bench_safety.png"),
                        help="where to draw the distributions (default runs/bench_safety.png)")
    safety.set_defaults(run=_safety)

    agent = benches.add_parser("agent", help="this DDPG + HER against Stable-Baselines3's, to a test success")
    add_training_options(agent)
    agent.add_argument("--target", type=float, default=0.9, help="test success to reach (default 0.9)")
    agent.add_argument("--learner", choices=("both", "mimir", "sb3"), default="both",
                       help="run one side only (to redo it after a failure); default both")
    agent.add_argument("--minutes", type=positive_float,
                       help="wall-clock budget per learner: each stops after the epoch that ends past it")
    agent.set_defaults(run=_agent)

    ray_bench = benches.add_parser("ray", help="training env steps per second on 1 and 2 Ray workers against the local trainer")
    ray_bench.add_argument("--cycles", type=positive_int, default=10)
    ray_bench.add_argument("--episode-steps", type=positive_int, default=100)
    ray_bench.set_defaults(run=_ray)

    for each in (sim, hmi, handover, vision, lever_link, expert, safety, ray_bench):
        each.add_argument("--seed", type=seed, default=0)
    for each in (sim, hmi, handover, vision, rig, ros2, lever_link, expert, safety, agent, ray_bench):
        each.add_argument("--json", type=path, help="write the figures to this JSON file")
