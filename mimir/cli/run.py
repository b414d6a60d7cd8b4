"""`mimir demo`, `mimir panel`, `mimir report`: sessions on a rig, and what their logs say."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mimir.cli.common import add_fields, dataclass_from, path, positive_float, positive_int, write_json
from mimir.gui import SCREENSHOT_TICKS
from mimir.session import AGENTS, LOOP_LEVER_SOURCES, SessionOptions
from models.errors import InvalidValue

SESSION_HELP = {
    "rig": "the simulated rig or the real arm",
    "port": "the real arm's serial port (with --rig omx)",
    "baudrate": "the arm's bus speed",
    "lever_port": "UDP port the lever sensor sends to",
    "lever_bind": "the address the lever link listens on",
    "lever_allow": "the lever sensor's address: readings from others are refused",
    "key": "the lever link's shared key file (mimir lever-sensor keygen); needed off loopback",
    "insecure": "take unauthenticated lever readings from off this machine",
    "lever_x": "the lever hinge's x in metres, within [0.23, 0.28]",
    "scene": "a scene file of the obstacles around the rig (TOML; models/scenes/ has two, docs/rig.md says how)",
    "lever_source": "what the loop reads the lever by: the potentiometer, or the fixed lever camera",
    "lever_camera": "the real rig's lever camera: a webcam index (0) or device (/dev/video2), realsense[:SERIAL], "
                    "or a video file or image folder (a recording)",
    "lever_camera_calibration": "the lever camera's intrinsics (mimir vision calibrate --chessboard; a RealSense "
                                "gives its own)",
    "lever_camera_pose": "the lever camera's pose in the world (mimir vision locate-lever-camera --views)",
    "agent": "who acts in AI control: the policy (models/policies/lever_pull, or --policy), the scripted "
             "expert, or auto: the policy if it was trained through the safety filter, else the expert",
    "policy": "a saved policy to use instead of the shipped one",
    "goal_deg": "goal lever angle in degrees",
    "seed": "the scripted operator's jitter",
    "run_dir": "where the run log (run.mcap) and report go (default runs/<command>-TIME)",
    "live": "serve the run live to Foxglove on this WebSocket port (0: any free one; the live extra)",
    "variation": "a simulated rig unlike the model (servos, friction, the lever, latency, where the lever stands, "
                 "its potentiometer), drawn from --seed within sim.variation.WIDE",
}
SESSION_CHOICES = {"rig": ("sim", "omx"), "agent": AGENTS, "lever_source": LOOP_LEVER_SOURCES}


def _demo(args: argparse.Namespace) -> int:
    options = dataclass_from(args, SessionOptions)
    if args.gui:
        from mimir.gui import run_panel

        return run_panel(options, "scripted", kind="demo")
    from hmi.report import report
    from mimir.session import run_demo

    summary = run_demo(options)
    print(f"cooperation challenge on the {'real' if options.rig == 'omx' else 'simulated'} rig ({summary['agent']}):")
    if summary["rig_variation"]:
        print("  the rig varied: " + ", ".join(f"{k} {v}" for k, v in summary["rig_variation"].items()))
    final = summary["final_angle_deg"]
    final = "no lever reading" if final is None else f"final lever angle {final:+.2f} deg"
    print(f"  goal {summary['goal_deg']:+.1f} deg, {final}: "
          f"{'SUCCESS' if summary['success'] else 'FAILED'}; bulb {'lit' if summary['bulb_lit'] else 'never lit'}")
    print(f"  states: {' -> '.join(summary['states_visited'])}")
    print(f"  {summary['duration_s']:.1f} s of rig time in {summary['wall_time_s']:.1f} s; collision ticks "
          f"{summary['collision_ticks']}; filter interventions {summary['interventions']} of {summary['ticks']} ticks, "
          f"backup plan {summary['backup_used']}, closest approach {summary['min_clearance_m'] * 1e3:.1f} mm")
    log = Path(summary["run_log"])
    page = report(log, log.parent / "report")
    print(f"  run log {log} (open it in Foxglove); report {page}")
    write_json(args.json, summary)
    return 0 if summary["success"] else 1


def _panel(args: argparse.Namespace) -> int:
    from mimir.gui import run_panel

    return run_panel(dataclass_from(args, SessionOptions), args.camera, args.screenshot, args.ticks)


def _report(args: argparse.Namespace) -> int:
    from hmi.report import report

    if not args.log.is_file():
        raise InvalidValue(f"no run log {args.log}; give the run.mcap a `mimir demo` run wrote")
    out = args.out_folder or args.log.parent / "report"
    try:
        out.mkdir(parents=True, exist_ok=True)
        page = report(args.log, out)
    except OSError as error:
        raise InvalidValue(f"cannot write the report into {out} ({error.strerror}); give another --out") from None
    print(f"wrote {page} and its figures")
    return 0


def _recover(args: argparse.Namespace) -> int:
    from hmi.runlog import recover

    if not args.log.is_file():
        raise InvalidValue(f"no run log {args.log}; give the run.mcap of a run")
    out, count = recover(args.log, args.recovered_log)
    print(f"wrote {out}: {count} messages, with the summary MCAP's readers need")
    return 0


RIG_FIELDS = ("rig", "port", "baudrate", "lever_port", "lever_bind", "lever_allow", "key", "insecure", "lever_x",
              "scene", "variation", "seed", "live", "lever_source", "lever_camera", "lever_camera_calibration",
              "lever_camera_pose")  # the session options that choose and open a rig (and --live)


def _ros2_bridge(args: argparse.Namespace) -> int:
    try:
        import rclpy  # noqa: F401
    except ImportError:
        raise InvalidValue("mimir ros2 bridge needs ROS 2's rclpy: install the ros2 extra "
                           "(pip install -e '.[ros2]')") from None
    from mimir.rigs import open_rig
    from mimir.ros2_bridge import COMMAND_TOPIC, LIVE_TOPICS, Bridge
    from mimir.session import live_view

    options = dataclass_from(args, SessionOptions)
    rig = open_rig(options)
    try:
        bridge = Bridge(rig, live=live_view(options.live, LIVE_TOPICS))
    except BaseException:
        rig.close()
        raise
    print(f"the safety filter between {COMMAND_TOPIC} and the {'real' if options.rig == 'omx' else 'simulated'} arm "
          f"(Ctrl-C stops)", flush=True)
    try:
        bridge.run(args.seconds)
    finally:
        try:
            bridge.close()
        finally:
            rig.close()
        latency = np.percentile(bridge.latencies, [50, 99]) * 1e3 if bridge.latencies else None
        print(f"{bridge.accepted} commands taken, dropped {dict(bridge.dropped) or 'none'}"
              + (f"; command to arm p50 {latency[0]:.1f} ms, p99 {latency[1]:.1f} ms" if latency is not None else ""))
    return 0


def add_commands(commands) -> None:
    demo = commands.add_parser("demo", help="the cooperation challenge on the simulated rig, scripted operator")
    add_fields(demo, SessionOptions, SESSION_HELP, SESSION_CHOICES)
    demo.add_argument("--json", type=path, help="write the summary here")
    demo.add_argument("--gui", action="store_true", help="show the run in the operator panel (needs a display)")
    demo.set_defaults(run=_demo)

    panel = commands.add_parser("panel", help="the operator panel on the simulated or the real rig")
    add_fields(panel, SessionOptions, SESSION_HELP, SESSION_CHOICES)
    panel.add_argument("--camera", default="scripted",
                       help="'scripted' (the demo's scripted operator), a webcam index, 'realsense', a video "
                            "file or an image folder")
    panel.add_argument("--screenshot", type=path, help="run --ticks ticks, save the panel as a PNG and exit")
    panel.add_argument("--ticks", type=positive_int, default=SCREENSHOT_TICKS, help="ticks before the screenshot")
    panel.set_defaults(run=_panel)

    report_cmd = commands.add_parser("report", help="the figures of a run from its log")
    report_cmd.add_argument("log", type=path, help="a run log (run.mcap)")
    report_cmd.add_argument("--out", type=path, dest="out_folder",
                            help="folder for the PNGs and index.html (default: beside the log)")
    report_cmd.set_defaults(run=_report)

    log_cmd = commands.add_parser("log", help="run logs")
    log_parts = log_cmd.add_subparsers(dest="part", required=True)
    recover_cmd = log_parts.add_parser("recover", help="a killed run's log as a complete MCAP file")
    recover_cmd.add_argument("log", type=path, help="the run.mcap a killed run left")
    recover_cmd.add_argument("--out", type=path, dest="recovered_log",
                             help="where to write it (default LOG.recovered.mcap)")
    recover_cmd.set_defaults(run=_recover)

    ros2 = commands.add_parser("ros2", help="ROS 2: the safety filter for any ROS 2 command source")
    ros2_parts = ros2.add_subparsers(dest="part", required=True)
    bridge = ros2_parts.add_parser("bridge", help="/mimir/joint_command through the filter to the arm; "
                                                  "/joint_states, /mimir/lever_angle, /mimir/safety back")
    add_fields(bridge, SessionOptions, SESSION_HELP, SESSION_CHOICES,
               skip=tuple(f for f in SessionOptions.__dataclass_fields__ if f not in RIG_FIELDS))
    bridge.add_argument("--seconds", type=positive_float, help="stop after this long (default: at Ctrl-C)")
    bridge.set_defaults(run=_ros2_bridge)
