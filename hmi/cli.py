"""The `mimir` command.

  mimir demo            the cooperation challenge on the simulated rig with a scripted operator
  mimir report LOG      the figures of a run from its log
  mimir vision calibrate  camera intrinsics and mount from views of the lever's markers
  mimir bench vision    the lever estimator against the simulator's ground truth
  mimir panel           the operator panel (PySide6) on the simulated rig
  mimir bench sim       env steps per second and the ratio to raw MuJoCo
  mimir bench expert    the scripted expert on LeverPull episodes
  mimir bench rig       the bus cycle against the Dynamixel bus emulator
  mimir bench hmi       per-frame latency from a camera image to the filtered command
  mimir bench safety    raw against filtered commands in MuJoCo: collisions, limits, latency
  mimir bench agent     this DDPG + HER against Stable-Baselines3 to a test success: wall-clock, env steps
  mimir lever-sensor    send (Raspberry Pi) / listen (host): the lever potentiometer over UDP
  mimir rig check       what is on the Dynamixel bus, and its health
  mimir train / eval    DDPG + HER on a goal environment; a saved policy's success rate
  mimir average         one policy from the mean weights of a run's epoch checkpoints
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

# Before numpy loads: every matrix here is small (the safety filter's QP rows are 310 x 40), and
# OpenBLAS's threads cost more than they give; with two threads on two busy cores the filter's
# p50 was 2.4 ms, with one 0.86 ms.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

AGENTS = ("auto", "policy", "expert")  # who acts in AI control (hmi.demo.make_agent)
LEVER_SOURCES = ("measured", "estimated", "vision")  # sim.lever_pull.LEVER_SOURCES, without importing MuJoCo


def _headless() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")


def _demo(args: argparse.Namespace) -> int:
    from hmi import demo

    if args.gui:
        from hmi.panel import run_panel

        return run_panel("scripted", goal_deg=args.goal_deg, agent=args.agent)

    run_dir = args.run_dir or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    summary = demo.run(goal_deg=args.goal_deg, lever_x=args.lever_x, agent=args.agent, policy=args.policy,
                       seed=args.seed, log_path=run_dir / "run.mcap", rig=_rig(args))
    print(f"cooperation challenge on the {'real' if args.rig == 'omx' else 'simulated'} rig ({summary['agent']}):")
    final = summary["final_angle_deg"]
    final = "no lever reading" if final is None or math.isnan(final) else f"final lever angle {final:+.2f} deg"
    print(f"  goal {summary['goal_deg']:+.1f} deg, {final}: "
          f"{'SUCCESS' if summary['success'] else 'FAILED'}; bulb {'lit' if summary['bulb_lit'] else 'never lit'}")
    print(f"  states: {' -> '.join(summary['states_visited'])}")
    print(f"  {summary['duration_s']:.1f} s of rig time in {summary['wall_time_s']:.1f} s; collisions "
          f"{summary['collisions']}; filter interventions {summary['interventions']} of {summary['ticks']} ticks, "
          f"backup plan {summary['backup_used']}, closest approach {summary['min_clearance_m'] * 1e3:.1f} mm")
    from hmi.report import report

    page = report(run_dir / "run.mcap", run_dir / "report")
    print(f"  run log {run_dir / 'run.mcap'} (open it in Foxglove); report {page}")
    _write_json(args.json, summary)
    return 0 if summary["success"] else 1


def _report(args: argparse.Namespace) -> int:
    from hmi.report import report

    if not args.log.is_file():
        raise ValueError(f"no run log {args.log}; give the run.mcap a `mimir demo` run wrote")
    page = report(args.log, args.out or args.log.parent / "report")
    print(f"wrote {page} and its figures")
    return 0


def _panel(args: argparse.Namespace) -> int:
    from hmi.panel import run_panel

    return run_panel(args.camera, args.screenshot, args.ticks, args.goal_deg, args.agent, _rig(args))


def _rig(args: argparse.Namespace):
    """--rig sim (the default) or --rig omx --port P: the simulated rig or the real arm."""
    from hmi.rigs import omx_rig, sim_rig

    if args.rig == "omx" and not args.port:
        raise ValueError("--rig omx needs --port, the arm's serial port (e.g. /dev/ttyUSB0)")
    if args.rig == "omx":
        return omx_rig(args.port, args.baudrate, args.lever_port, args.lever_x)
    return sim_rig(args.lever_x)


def _bench_hmi(args: argparse.Namespace) -> int:
    from hmi.bench import benchmark, format_table

    figures = benchmark(frames=args.frames, seed=args.seed, agent=args.agent)
    print(format_table(figures))
    _write_json(args.json, figures)
    return 0


def _bench_handover(args: argparse.Namespace) -> int:
    from hmi.bench import handover

    figures = handover(poses=args.poses, seed=args.seed, agent=args.agent)
    for i, r in enumerate(figures["results"]):
        print(f"pose {i}: q {r['q']}, goal {math.degrees(r['goal']):+.1f} deg: "
              f"{'SUCCESS' if r['success'] else 'FAILED (' + r['phase'] + ')'}, final error {r['final_error_deg']:.2f} deg, "
              f"collision ticks {r['collision_ticks']}")
    print(f"{figures['successes']}/{figures['poses']} hand-overs succeeded ({figures['agent']}); "
          f"collision ticks {figures['collision_ticks']}")
    _write_json(args.json, figures)
    return 0


def _bench_vision(args: argparse.Namespace) -> int:
    from vision.bench import benchmark, format_table, plot

    figures = benchmark(frames=args.frames, seed=args.seed)
    print(format_table(figures))
    if args.in_loop:
        from vision.bench import format_in_loop, in_loop

        figures["in_loop"] = in_loop(args.in_loop, seed=args.seed)
        print(format_in_loop(figures["in_loop"]))
    if args.png:
        plot(figures, args.png)
        print(f"wrote {args.png}")
    if args.write_config:
        fit = figures["estimate_noise_fit"]
        args.write_config.parent.mkdir(parents=True, exist_ok=True)
        args.write_config.write_text("# LeverPull's `estimated` lever source fitted by `mimir bench vision`\n"
                                     "[lever_pull.estimate]\n" + "".join(f"{k} = {v:.6f}\n" for k, v in fit.items()))
        print(f"wrote {args.write_config} (use it with --config)")
    _write_json(args.json, figures)
    return 0


def _vision_calibrate(args: argparse.Namespace) -> int:
    from vision import calibration
    from vision.estimator import Intrinsics, LeverEstimator

    if (args.views is None) == (args.sim_views is None):
        raise ValueError("give --views DIR (images and poses.json from the rig) or --sim-views N (rendered)")
    if args.views is not None:
        views, (width, height) = calibration.load_views(args.views, LeverEstimator(Intrinsics.d435(640, 480)))
    else:
        from vision.bench import HEIGHT, WIDTH, rendered_views

        views, (width, height) = rendered_views(args.sim_views, args.seed), (WIDTH, HEIGHT)
    intrinsics = calibration.calibrate_intrinsics(views, width, height)
    mount = calibration.calibrate_mount(views, intrinsics)
    print(f"{len(views)} views: fx {intrinsics.fx:.1f} fy {intrinsics.fy:.1f} cx {intrinsics.cx:.1f} "
          f"cy {intrinsics.cy:.1f} px, distortion {', '.join(f'{d:.4f}' for d in intrinsics.distortion)}")
    print(f"camera in the tool frame: translation {', '.join(f'{v * 1e3:.1f}' for v in mount[:3, 3])} mm")
    calibration.save(args.out, intrinsics, mount)
    print(f"wrote {args.out}")
    return 0


def _bench_rig(args: argparse.Namespace) -> int:
    from rig.bench import benchmark, format_table

    figures = benchmark(cycles=args.cycles)
    print(format_table(figures))
    _write_json(args.json, figures)
    return 0


def _bench_expert(args: argparse.Namespace) -> int:
    import sim
    from sim.expert import run_episode

    config = sim.LeverPullConfig.from_toml(args.config) if args.config else sim.LeverPullConfig()
    if args.lever_source:
        config = config.with_overrides(lever_source=args.lever_source)
    env = sim.LeverPullEnv(config)
    options = {}
    if args.goal_deg is not None:
        options["goal"] = math.radians(args.goal_deg)
    if args.lever_x is not None:
        options["lever_base_x"] = args.lever_x
    successes = 0
    for episode in range(args.episodes):
        result = run_episode(env, seed=args.seed + episode, options=options or None)
        successes += result["success"]
        print(_describe(episode, result))
    print(f"success {successes}/{args.episodes}")
    env.close()
    return 0 if successes == args.episodes else 1


def _describe(episode: int, result: dict) -> str:
    start = "on the lever" if result["start_on_lever"] else "from home"
    collisions = ", ".join(f"{part} on {what}" for part, what in result["collisions"]) or "none"
    return (f"episode {episode}: goal {math.degrees(result['goal']):+.1f} deg, start {start} at "
            f"{math.degrees(result['start_angle']):+.1f} deg, final {math.degrees(result['final_angle']):+.1f} deg, "
            f"{'SUCCESS' if result['success'] else 'FAILED'} after {result['steps']} steps "
            f"(expert phase {result['phase']}), collisions: {collisions}")


def _bench_sim(args: argparse.Namespace) -> int:
    from sim.bench import benchmark, format_table, kinematics_agreement

    figures = benchmark(steps=args.steps, seed=args.seed)
    figures["kinematics"] = kinematics_agreement(args.configurations, seed=args.seed)
    print(format_table(figures))
    _write_json(args.json, figures)
    return 0


def _bench_safety(args: argparse.Namespace) -> int:
    from safety.bench import benchmark, format_table, plot

    def progress(text: str) -> None:
        print(f"\r{text:<60}", end="", file=sys.stderr, flush=True)

    from agent.policy import SHIPPED

    policy = args.policy or (SHIPPED if SHIPPED.with_suffix(".pt").exists() else None)
    figures = benchmark(episodes=args.episodes, seed=args.seed, reference_samples=args.reference_samples,
                        progress=progress, policy=policy, **({"solver": args.solver} if args.solver else {}))
    print(file=sys.stderr)
    print(format_table(figures))
    args.png.parent.mkdir(parents=True, exist_ok=True)
    plot(figures, args.png)
    print(f"wrote {args.png}")
    figures.pop("latency_samples_ms")  # drawn above; too many numbers for the JSON
    _write_json(args.json, figures)
    return 0


def _address(text: str, default_host: str) -> tuple[str, int]:
    from rig.lever_link import PORT

    host, _, port = text.rpartition(":") if ":" in text else (text, "", str(PORT))
    try:
        return host or default_host, int(port)
    except ValueError:
        raise ValueError(f"{text!r} is not HOST[:PORT]") from None


def _lever_send(args: argparse.Namespace) -> int:
    import threading

    from rig.lever_link import LeverSender, Mcp3001, open_spi

    sender = LeverSender(Mcp3001(open_spi(args.spi_bus, args.spi_device)), _address(args.to, "127.0.0.1"),
                         rate=args.rate)
    print(f"sending the lever angle to {sender.target[0]}:{sender.target[1]} at {args.rate:g} Hz (Ctrl-C stops)")
    stop = threading.Event()
    try:
        sender.run(stop)
    except KeyboardInterrupt:
        pass
    finally:
        sender.close()
    return 0


def _lever_listen(args: argparse.Namespace) -> int:

    from rig.lever_link import LeverReceiver

    receiver = LeverReceiver(_address(args.bind, "0.0.0.0"), allowed_senders=args.allow or None)
    print(f"listening on {receiver.address[0]}:{receiver.address[1]} (Ctrl-C stops)")
    end = time.monotonic() + args.seconds if args.seconds else float("inf")
    try:
        while time.monotonic() < end:
            reading = receiver.latest()
            print(f"lever {math.degrees(reading.angle):+7.2f} deg" if reading else "lever: no fresh reading",
                  flush=True)
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        receiver.close()
    print("counts:", receiver.stats())
    return 0


def _rig_check(args: argparse.Namespace) -> int:
    from rig.dynamixel import ALL_IDS, survey

    found, missing = survey(args.port, args.baudrate)
    print(f"{'id':>3} {'model':>6} {'fw':>3} {'volt':>6} {'temp':>5} {'torque':>6}  errors")
    for s in found:
        print(f"{s.servo_id:>3} {s.model:>6} {s.firmware:>3} {s.voltage:>5.1f}V {s.temperature:>4}C "
              f"{'on' if s.torque else 'off':>6}  {', '.join(s.hardware_error) or '-'}")
    for servo_id in missing:
        print(f"{servo_id:>3}  missing: no answer to a ping")
    faulty = [s.servo_id for s in found if s.hardware_error or s.model != 1020]
    healthy = not missing and not faulty
    print(f"bus {args.port}: {len(found)}/{len(ALL_IDS)} servos answer" + ("" if healthy else
          f"; missing {missing or 'none'}, faulty {faulty or 'none'}"))
    return 0 if healthy else 1


def _options(pairs: list[str] | None) -> dict:
    """KEY=VALUE environment options; values are read as JSON when they parse, else as text."""
    options = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"environment option {pair!r} is not KEY=VALUE")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options


def _training_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", default="mimir/LeverPull-v0", help="gymnasium id of a goal environment")
    parser.add_argument("--env-module", default="sim", help="module that registers it (default: sim)")
    parser.add_argument("--env-option", action="append", help="KEY=VALUE passed to gymnasium.make (repeat)")
    parser.add_argument("--epochs", type=_positive_int)
    parser.add_argument("--cycles", type=_positive_int)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--demos", type=int, metavar="N",
                        help="record N successful episodes of --expert first and learn from them too "
                             "(DDPG + HER + demonstrations, Nair et al. 2018; default 0: the thesis's method)")
    parser.add_argument("--expert", default="sim.expert:ScriptedExpert",
                        help="MODULE:NAME of the expert for --demos (default: LeverPull's scripted expert)")


def _her_config(args: argparse.Namespace):
    from agent.her import HerConfig

    overrides = {k: v for k, v in (("epochs", args.epochs), ("cycles", args.cycles), ("seed", args.seed),
                                   ("demo_episodes", args.demos)) if v is not None}
    return HerConfig(**overrides)


def _bench_agent(args: argparse.Namespace) -> int:
    from agent.bench import LEARNERS, benchmark, format_table

    budget_s = math.inf if args.minutes is None else 60.0 * args.minutes
    figures = benchmark(args.env, _options(args.env_option), args.env_module, _her_config(args), args.target,
                        args.expert, progress=lambda line: print(line, file=sys.stderr, flush=True),
                        budget_s=budget_s, learners=LEARNERS if args.learner == "both" else (args.learner,))
    print(format_table(figures))
    _write_json(args.json, figures)
    return 0


def _train(args: argparse.Namespace) -> int:
    from agent.train import plot_history, train

    config = _her_config(args)
    began = time.perf_counter()

    def progress(state: dict) -> None:
        success = state.get("test_success")
        print(f"\repoch {state['epoch']:>3}/{config.epochs} cycle {state.get('cycle', config.cycles):>3}/{config.cycles}"
              f"  test success {'-' if success is None else f'{success:.2f}'}"
              f"  reward {state.get('mean_reward', float('nan')):7.3f}  Q {state.get('mean_q', float('nan')):7.2f}"
              f"  {time.perf_counter() - began:6.0f} s", end="", file=sys.stderr, flush=True)

    def checkpoint(policy, history: list[dict]) -> None:
        policy.save(args.out)
        if args.keep_epochs:
            policy.save(f"{args.out}.e{history[-1]['epoch']}")

    state_dir = Path(str(args.out) + ".state")
    policy, history = train(args.env, config, _options(args.env_option), args.env_module, progress, checkpoint,
                            state_dir=state_dir, resume=args.resume, expert=args.expert, until=args.until)
    print(file=sys.stderr)
    weights, meta = policy.save(args.out)
    plot = weights.with_suffix(".png")
    plot_history(history, plot)
    print(f"trained {len(history)} epochs in {time.perf_counter() - began:.0f} s; final test success "
          f"{history[-1]['test_success']:.2f}; wrote {weights}, {meta}, {plot}")
    return 0


def _average(args: argparse.Namespace) -> int:
    from agent.policy import Policy, average

    weights, meta = average([Policy.load(path) for path in args.policies]).save(args.out)
    print(f"averaged {len(args.policies)} policies into {weights}, {meta}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    from agent.policy import Policy
    from agent.train import evaluate

    policy = Policy.load(args.policy)
    overrides = _options(args.env_option)
    if args.lever_source:
        overrides["lever_source"] = args.lever_source
    result = evaluate(policy, args.episodes, args.seed, overrides, args.env_module)
    low, high = result["ci95"]
    print(f"{result['env_id']}: success {result['successes']}/{result['episodes']} = {result['success_rate']:.3f} "
          f"(95 % Wilson interval {low:.3f}-{high:.3f})")
    _write_json(args.json, result)
    return 0


def _write_json(path: Path | None, figures: dict) -> None:
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(figures, indent=2) + "\n")
    print(f"wrote {path}")


def _rig_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rig", choices=("sim", "omx"), default="sim", help="the simulated rig or the real arm")
    parser.add_argument("--port", help="the real arm's serial port (with --rig omx)")
    parser.add_argument("--baudrate", type=_positive_int, default=1_000_000)
    parser.add_argument("--lever-port", type=int, help="UDP port the lever sensor sends to (default: the link's)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mimir", description="Human-machine cooperation on an OpenManipulator-X.")
    commands = parser.add_subparsers(dest="command", required=True)

    demo = commands.add_parser("demo", help="the cooperation challenge on the simulated rig, scripted operator")
    demo.add_argument("--goal-deg", type=float, default=-45.0, help="goal lever angle in degrees (default -45)")
    demo.add_argument("--lever-x", type=float, help="lever base x in metres, within [0.23, 0.28]")
    demo.add_argument("--agent", choices=AGENTS, default="auto",
                      help="who acts in AI control: the policy (models/policies/lever_pull, or --policy), the "
                           "scripted expert, or auto: the policy if it was trained through the safety filter "
                           "(env option safety_filter=true), else the expert")
    demo.add_argument("--policy", type=Path, help="a saved policy to use instead of the shipped one")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--json", type=Path, help="write the summary here")
    _rig_options(demo)
    demo.add_argument("--run-dir", type=Path, help="where the run log and report go (default runs/demo-TIME)")
    demo.add_argument("--gui", action="store_true", help="show the run in the operator panel (needs a display)")
    demo.set_defaults(run=_demo)

    vision_cmd = commands.add_parser("vision", help="the end-effector camera")
    vision_commands = vision_cmd.add_subparsers(dest="vision", required=True)
    calibrate = vision_commands.add_parser("calibrate", help="camera intrinsics and the camera mount (hand-eye)")
    calibrate.add_argument("--views", type=Path, help="folder of images with poses.json (joint angles per image)")
    calibrate.add_argument("--sim-views", type=_positive_int, help="render this many views in the simulator instead")
    calibrate.add_argument("--seed", type=int, default=0)
    calibrate.add_argument("--out", type=Path, default=Path("runs/camera_calibration.json"))
    calibrate.set_defaults(run=_vision_calibrate)

    report_cmd = commands.add_parser("report", help="the figures of a run from its log")
    report_cmd.add_argument("log", type=Path, help="a run log (run.mcap)")
    report_cmd.add_argument("--out", type=Path, help="folder for the PNGs and index.html (default: beside the log)")
    report_cmd.set_defaults(run=_report)

    panel = commands.add_parser("panel", help="the operator panel on the simulated rig")
    panel.add_argument("--camera", default="scripted",
                       help="'scripted' (the demo's scripted operator), a webcam index, 'realsense', a video "
                            "file or an image folder")
    panel.add_argument("--goal-deg", type=float, default=-45.0)
    panel.add_argument("--agent", choices=AGENTS, default="auto")
    panel.add_argument("--screenshot", type=Path, help="run --ticks ticks, save the panel as a PNG and exit")
    panel.add_argument("--ticks", type=_positive_int, default=260)
    _rig_options(panel)
    panel.add_argument("--lever-x", type=float, help="the lever hinge's x in metres, within [0.23, 0.28]")
    panel.set_defaults(run=_panel)

    bench = commands.add_parser("bench", help="benchmarks that print figures")
    benches = bench.add_subparsers(dest="bench", required=True)
    bench_sim = benches.add_parser("sim", help="env steps/s and the ratio to raw mj_step")
    bench_sim.add_argument("--steps", type=_positive_int, default=4000)
    bench_sim.add_argument("--seed", type=int, default=0)
    bench_sim.add_argument("--configurations", type=_positive_int, default=1000,
                           help="random joint configurations for the kinematics agreement")
    bench_sim.add_argument("--json", type=Path, help="write the figures to this JSON file")
    bench_sim.set_defaults(run=_bench_sim)
    bench_hmi = benches.add_parser("hmi", help="per-frame latency from image to filtered command")
    bench_hmi.add_argument("--frames", type=_positive_int, default=300)
    bench_hmi.add_argument("--seed", type=int, default=0)
    bench_hmi.add_argument("--agent", choices=AGENTS, default="auto")
    bench_hmi.add_argument("--json", type=Path)
    bench_hmi.set_defaults(run=_bench_hmi)
    bench_handover = benches.add_parser("handover", help="AI control from random poses an operator leaves")
    bench_handover.add_argument("--poses", type=_positive_int, default=20)
    bench_handover.add_argument("--seed", type=int, default=0)
    bench_handover.add_argument("--agent", choices=AGENTS, default="auto")
    bench_handover.add_argument("--json", type=Path)
    bench_handover.set_defaults(run=_bench_handover)
    bench_vision = benches.add_parser("vision", help="the lever estimator against the simulator's truth")
    bench_vision.add_argument("--frames", type=_positive_int, default=300)
    bench_vision.add_argument("--seed", type=int, default=0)
    bench_vision.add_argument("--json", type=Path)
    bench_vision.add_argument("--png", type=Path, help="errors against lever angle and camera distance")
    bench_vision.add_argument("--write-config", type=Path, help="write the fitted [lever_pull.estimate] table here")
    bench_vision.add_argument("--in-loop", type=int, default=0, metavar="EPISODES",
                              help="also run the scripted expert on the vision source this many episodes")
    bench_vision.set_defaults(run=_bench_vision)
    bench_rig = benches.add_parser("rig", help="the bus cycle through dynamixel-sdk against the bus emulator")
    bench_rig.add_argument("--cycles", type=_positive_int, default=500)
    bench_rig.add_argument("--json", type=Path)
    bench_rig.set_defaults(run=_bench_rig)
    bench_expert = benches.add_parser("expert", help="the scripted expert on LeverPull episodes")
    bench_expert.add_argument("--episodes", type=_positive_int, default=10)
    bench_expert.add_argument("--seed", type=int, default=0)
    bench_expert.add_argument("--goal-deg", type=float, help="goal lever angle in degrees (default: drawn at random)")
    bench_expert.add_argument("--lever-x", type=float, help="lever base x in metres, within [0.23, 0.28]")
    bench_expert.add_argument("--config", type=Path,
                              help="TOML file with a [lever_pull] table (see sim/lever_pull.toml)")
    bench_expert.add_argument("--lever-source", choices=LEVER_SOURCES,
                              help="what the expert sees of the lever (default: the config's, measured)")
    bench_expert.set_defaults(run=_bench_expert)
    bench_safety = benches.add_parser("safety", help="raw against filtered on the expert and adversarial streams")
    bench_safety.add_argument("--episodes", type=_positive_int, default=5, help="episodes per scenario and mode")
    bench_safety.add_argument("--seed", type=int, default=0)
    bench_safety.add_argument("--reference-samples", type=int, default=10,
                              help="states on which the CasADi reference measures the linearisation gap (0: skip)")
    bench_safety.add_argument("--policy", type=Path, help="the policy for the policy scenarios (default: the shipped one)")
    bench_safety.add_argument("--solver", help="the filter's QP solver: daqp (dual active set, the default) or osqp")
    bench_safety.add_argument("--json", type=Path, help="write the figures to this JSON file")
    bench_safety.add_argument("--png", type=Path, default=Path("runs/bench_safety.png"),
                              help="where to draw the distributions (default runs/bench_safety.png)")
    bench_safety.set_defaults(run=_bench_safety)
    bench_agent = benches.add_parser("agent", help="this DDPG + HER against Stable-Baselines3's, to a test success")
    _training_options(bench_agent)
    bench_agent.add_argument("--target", type=float, default=0.9, help="test success to reach (default 0.9)")
    bench_agent.add_argument("--learner", choices=("both", "mimir", "sb3"), default="both",
                             help="run one side only (to redo it after a failure); default both")
    bench_agent.add_argument("--minutes", type=_positive_float,
                             help="wall-clock budget per learner: each stops after the epoch that ends past it")
    bench_agent.add_argument("--json", type=Path, help="write the figures to this JSON file")
    bench_agent.set_defaults(run=_bench_agent)

    train_cmd = commands.add_parser("train", help="train DDPG + HER on a goal environment")
    _training_options(train_cmd)
    train_cmd.add_argument("--out", type=Path, default=Path("runs/policy"), help="policy path, without suffix")
    train_cmd.add_argument("--keep-epochs", action="store_true",
                           help="keep every epoch's policy as OUT.eN too (for mimir average)")
    train_cmd.add_argument("--until", type=float, metavar="RATE",
                           help="stop after the first epoch whose test success reaches RATE (e.g. 0.97)")
    train_cmd.add_argument("--resume", action="store_true",
                           help="continue the run saved in OUT.state (to --epochs in all)")
    train_cmd.set_defaults(run=_train)

    average_cmd = commands.add_parser("average", help="one policy from the mean weights of a run's epoch checkpoints")
    average_cmd.add_argument("policies", nargs="+", type=Path, help="saved policies of one run (e.g. OUT.e90 ... OUT.e100)")
    average_cmd.add_argument("--out", type=Path, required=True, help="where to save the average, without suffix")
    average_cmd.set_defaults(run=_average)

    eval_cmd = commands.add_parser("eval", help="success rate of a saved policy on its environment")
    eval_cmd.add_argument("--policy", type=Path, required=True)
    eval_cmd.add_argument("--episodes", type=_positive_int, default=100)
    eval_cmd.add_argument("--lever-source", choices=LEVER_SOURCES)
    eval_cmd.add_argument("--env-module", help="module that registers the policy's environment")
    eval_cmd.add_argument("--env-option", action="append", help="KEY=VALUE overriding the recorded options")
    eval_cmd.add_argument("--seed", type=int, default=0)
    eval_cmd.add_argument("--json", type=Path)
    eval_cmd.set_defaults(run=_eval)

    rig_cmd = commands.add_parser("rig", help="the real hardware")
    rig_parts = rig_cmd.add_subparsers(dest="part", required=True)
    check = rig_parts.add_parser("check", help="what is on the Dynamixel bus, and its health")
    check.add_argument("--port", default="/dev/ttyUSB0")
    check.add_argument("--baudrate", type=int, default=1_000_000)
    check.set_defaults(run=_rig_check)

    lever_sensor = commands.add_parser("lever-sensor", help="the lever potentiometer link")
    sides = lever_sensor.add_subparsers(dest="side", required=True)
    send = sides.add_parser("send", help="on the Raspberry Pi: read the MCP3001, send over UDP")
    send.add_argument("--to", required=True, help="the host, HOST[:PORT] (port 20000 by default)")
    send.add_argument("--spi-bus", type=int, default=0)
    send.add_argument("--spi-device", type=int, default=0)
    send.add_argument("--rate", type=float, default=10.0, help="readings a second")
    send.set_defaults(run=_lever_send)
    listen = sides.add_parser("listen", help="on the host: receive, validate and print the lever angle")
    listen.add_argument("--bind", default="0.0.0.0:20000", help="HOST:PORT to listen on")
    listen.add_argument("--allow", action="append", help="a sender address to accept (repeat; default: any)")
    listen.add_argument("--seconds", type=float, help="stop after this long")
    listen.set_defaults(run=_lever_listen)
    return parser


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0 or math.isinf(value):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def main(argv: list[str] | None = None) -> int:
    _headless()
    args = _parser().parse_args(argv)
    try:
        return args.run(args)
    except (ValueError, RuntimeError) as error:  # a problem the user can fix: one line, no traceback
        print(f"mimir: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
