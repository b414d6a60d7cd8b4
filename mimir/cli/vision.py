"""`mimir vision calibrate`: camera intrinsics and the end-effector camera's mount;
`mimir vision locate-lever-camera`: the fixed lever camera's pose in the world."""

from __future__ import annotations

import argparse
from pathlib import Path

from mimir.cli.common import path, positive_float, positive_int, seed
from models.errors import InvalidValue


def _calibrate(args: argparse.Namespace) -> int:
    from vision import calibration
    from vision.estimator import Intrinsics, LeverEstimator

    if sum(given is not None for given in (args.views, args.sim_views, args.chessboard)) != 1:
        raise InvalidValue("give --views DIR (images and poses.json from the rig), --sim-views N (rendered) or "
                           "--chessboard DIR (a camera alone: images of a printed chessboard)")
    if args.chessboard is not None:
        return _calibrate_chessboard(args)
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


def _calibrate_chessboard(args: argparse.Namespace) -> int:
    import cv2

    from hmi.camera import IMAGE_SUFFIXES, image_files
    from vision import calibration

    files = image_files(args.chessboard) if args.chessboard.is_dir() else []
    if not files:
        raise InvalidValue(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {args.chessboard}; give a folder of "
                           f"chessboard views")
    images = []
    for file in files:
        image = cv2.imread(str(file), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise InvalidValue(f"{file} is not an image OpenCV can read")
        images.append(image)
    intrinsics, rms, used = calibration.calibrate_chessboard(images, args.pattern, args.square)
    print(f"{used} of {len(images)} views: fx {intrinsics.fx:.1f} fy {intrinsics.fy:.1f} cx {intrinsics.cx:.1f} "
          f"cy {intrinsics.cy:.1f} px at {intrinsics.width}x{intrinsics.height}, reprojection {rms:.2f} px rms")
    calibration.save(args.out, intrinsics, None)
    print(f"wrote {args.out}")
    return 0


def _pattern(text: str) -> tuple[int, int]:
    """A chessboard's inner corners, COLUMNSxROWS."""
    columns, _, rows = text.lower().partition("x")
    if not (columns.isdigit() and rows.isdigit() and 3 <= int(columns) <= 50 and 3 <= int(rows) <= 50):
        raise argparse.ArgumentTypeError(f"must be inner corners as COLUMNSxROWS, 3 to 50 each (e.g. 9x6), got {text}")
    return int(columns), int(rows)


def _locate_lever_camera(args: argparse.Namespace) -> int:
    import json

    import numpy as np

    from models import lever, scene
    from vision.estimator import Intrinsics, rotation_between
    from vision.lever_camera import calibrate_camera_pose, model_camera_pose

    scene.check_lever_base_x(args.lever_x)
    if (args.views is None) == (args.sim_views is None):
        raise InvalidValue("give --views DIR (images and angles.json from the rig) or --sim-views N (rendered)")
    intrinsics = Intrinsics.simulated(camera=scene.LEVER_CAMERA)
    if args.calibration is not None:
        from mimir.rig_vision import read_intrinsics

        intrinsics = read_intrinsics(args.calibration)
    if args.views is not None:
        from vision.lever_camera import load_views

        views = load_views(args.views)
    else:
        from mimir.sim_vision import lever_camera_views

        angles = np.random.default_rng(args.seed).uniform(*lever.GOAL_RANGE, args.sim_views)
        views = lever_camera_views(list(angles), args.lever_x)
    hinge = scene.lever_base_position()
    hinge[0] = args.lever_x
    pose, rms = calibrate_camera_pose(views, intrinsics, hinge)
    model = model_camera_pose()
    turn = np.degrees(rotation_between(pose, model))
    print(f"{len(views)} views: camera at {', '.join(f'{v * 1e3:.1f}' for v in pose[:3, 3])} mm in the world, "
          f"reprojection {rms:.2f} px rms; {np.linalg.norm(pose[:3, 3] - model[:3, 3]) * 1e3:.1f} mm and "
          f"{turn:.2f} deg from where models/rig.xml puts it")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"camera_pose": pose.tolist(), "reprojection_px": rms, "lever_x": args.lever_x},
                                   indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


def add_commands(commands) -> None:
    vision_cmd = commands.add_parser("vision", help="the cameras: calibration")
    vision_commands = vision_cmd.add_subparsers(dest="vision", required=True)
    calibrate = vision_commands.add_parser("calibrate", help="camera intrinsics and the camera mount (hand-eye)")
    calibrate.add_argument("--views", type=path, help="folder of images with poses.json (joint angles per image)")
    calibrate.add_argument("--sim-views", type=positive_int, help="render this many views in the simulator instead")
    calibrate.add_argument("--chessboard", type=path, help="folder of images of a printed chessboard: the "
                           "intrinsics of a camera alone (the lever camera)")
    calibrate.add_argument("--pattern", type=_pattern, default=(9, 6), help="the chessboard's inner corners, "
                           "COLUMNSxROWS (default 9x6)")
    calibrate.add_argument("--square", type=positive_float, default=0.025, help="its squares' side in metres "
                           "(default 0.025)")
    calibrate.add_argument("--seed", type=seed, default=0)
    calibrate.add_argument("--out", type=path, default=Path("runs/camera_calibration.json"))
    calibrate.set_defaults(run=_calibrate)
    locate = vision_commands.add_parser("locate-lever-camera",
                                        help="the fixed lever camera's pose, from views at potentiometer angles")
    locate.add_argument("--views", type=path, help="folder of lever camera images with angles.json (rad per image)")
    locate.add_argument("--sim-views", type=positive_int, help="render this many views in the simulator instead")
    locate.add_argument("--calibration", type=path, help="the camera's intrinsics (mimir vision calibrate "
                        "--chessboard; default: the simulated lever camera's)")
    locate.add_argument("--lever-x", type=float, default=0.245, help="where the lever stands on its rail (m)")
    locate.add_argument("--seed", type=seed, default=0)
    locate.add_argument("--out", type=path, default=Path("runs/lever_camera.json"))
    locate.set_defaults(run=_locate_lever_camera)
