"""`mimir vision calibrate`: camera intrinsics and the end-effector camera's mount."""

from __future__ import annotations

import argparse
from pathlib import Path

from mimir.cli.common import positive_int, seed
from models.errors import InvalidValue


def _calibrate(args: argparse.Namespace) -> int:
    from vision import calibration
    from vision.estimator import Intrinsics, LeverEstimator

    if (args.views is None) == (args.sim_views is None):
        raise InvalidValue("give --views DIR (images and poses.json from the rig) or --sim-views N (rendered)")
    if args.views is not None:
        views, (width, height) = calibration.load_views(args.views, LeverEstimator(Intrinsics.d435(640, 480)))
    else:
        from mimir.sim_vision import HEIGHT, WIDTH, rendered_views

        views, (width, height) = rendered_views(args.sim_views, args.seed), (WIDTH, HEIGHT)
    intrinsics = calibration.calibrate_intrinsics(views, width, height)
    mount = calibration.calibrate_mount(views, intrinsics)
    print(f"{len(views)} views: fx {intrinsics.fx:.1f} fy {intrinsics.fy:.1f} cx {intrinsics.cx:.1f} "
          f"cy {intrinsics.cy:.1f} px, distortion {', '.join(f'{d:.4f}' for d in intrinsics.distortion)}")
    print(f"camera in the tool frame: translation {', '.join(f'{v * 1e3:.1f}' for v in mount[:3, 3])} mm")
    calibration.save(args.out, intrinsics, mount)
    print(f"wrote {args.out}")
    return 0


def add_commands(commands) -> None:
    vision_cmd = commands.add_parser("vision", help="the end-effector camera")
    vision_commands = vision_cmd.add_subparsers(dest="vision", required=True)
    calibrate = vision_commands.add_parser("calibrate", help="camera intrinsics and the camera mount (hand-eye)")
    calibrate.add_argument("--views", type=Path, help="folder of images with poses.json (joint angles per image)")
    calibrate.add_argument("--sim-views", type=positive_int, help="render this many views in the simulator instead")
    calibrate.add_argument("--seed", type=seed, default=0)
    calibrate.add_argument("--out", type=Path, default=Path("runs/camera_calibration.json"))
    calibrate.set_defaults(run=_calibrate)
