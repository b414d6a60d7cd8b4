"""A camera calibrated alone from views of a printed chessboard (the lever camera's intrinsics)."""

import cv2
import numpy as np
import pytest

from models.errors import InvalidValue
from vision.calibration import calibrate_chessboard

PATTERN, SQUARE, PIXELS_PER_SQUARE, BORDER = (9, 6), 0.025, 40, 40
TRUE = np.array([[610.0, 0.0, 322.0], [0.0, 606.0, 236.0], [0.0, 0.0, 1.0]])  # the camera the views are made with


def board_texture() -> np.ndarray:
    """The chessboard (PATTERN inner corners, so one square more each way) on white, as printed."""
    columns, rows = PATTERN[0] + 1, PATTERN[1] + 1
    texture = np.full((rows * PIXELS_PER_SQUARE + 2 * BORDER, columns * PIXELS_PER_SQUARE + 2 * BORDER), 255, np.uint8)
    for row in range(rows):
        for column in range(columns):
            if (row + column) % 2 == 0:
                top, left = BORDER + row * PIXELS_PER_SQUARE, BORDER + column * PIXELS_PER_SQUARE
                texture[top:top + PIXELS_PER_SQUARE, left:left + PIXELS_PER_SQUARE] = 0
    return texture


def views(count: int, seed: int = 3) -> list[np.ndarray]:
    """The board seen by TRUE from `count` random tilts and distances (the board's plane mapped by the
    homography K [r1 r2 t], the texture's pixels first carried to metres from the first inner corner)."""
    rng = np.random.default_rng(seed)
    texture, first_corner = board_texture(), BORDER + PIXELS_PER_SQUARE
    to_metres = np.array([[SQUARE / PIXELS_PER_SQUARE, 0.0, -first_corner * SQUARE / PIXELS_PER_SQUARE],
                          [0.0, SQUARE / PIXELS_PER_SQUARE, -first_corner * SQUARE / PIXELS_PER_SQUARE],
                          [0.0, 0.0, 1.0]])
    centre = np.array([(PATTERN[0] - 1) * SQUARE / 2, (PATTERN[1] - 1) * SQUARE / 2, 0.0])
    images = []
    for _ in range(count):
        rotation = cv2.Rodrigues(rng.uniform(-0.5, 0.5, 3))[0]
        translation = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), rng.uniform(0.45, 0.6)]) \
            - rotation @ centre
        homography = TRUE @ np.column_stack([rotation[:, 0], rotation[:, 1], translation]) @ to_metres
        images.append(cv2.warpPerspective(texture, homography, (640, 480), flags=cv2.INTER_AREA, borderValue=128))
    return images


def test_the_chessboard_gives_back_the_camera_that_saw_it():
    intrinsics, rms, used = calibrate_chessboard(views(12), PATTERN, SQUARE)
    assert used == 12 and rms < 0.5
    assert intrinsics.fx == pytest.approx(TRUE[0, 0], rel=0.01) and intrinsics.fy == pytest.approx(TRUE[1, 1], rel=0.01)
    assert abs(intrinsics.cx - TRUE[0, 2]) < 4.0 and abs(intrinsics.cy - TRUE[1, 2]) < 4.0
    assert (intrinsics.width, intrinsics.height) == (640, 480)


def test_too_few_boards_found_names_the_pattern():
    with pytest.raises(InvalidValue, match="inner corners"):
        calibrate_chessboard(views(12), (8, 6), SQUARE)  # a pattern miscounted: no board is found
    with pytest.raises(InvalidValue, match="3 of 3 views; 6 are needed"):
        calibrate_chessboard(views(3), PATTERN, SQUARE)


def test_calibrate_chessboard_writes_intrinsics_the_real_rig_s_lever_camera_reads(tmp_path, capsys):
    from mimir.cli import main
    from mimir.rig_vision import read_intrinsics

    for i, image in enumerate(views(8)):
        cv2.imwrite(str(tmp_path / f"board_{i}.png"), image)
    out = tmp_path / "lever_camera_intrinsics.json"
    assert main(["vision", "calibrate", "--chessboard", str(tmp_path), "--pattern", "9x6", "--square", "0.025",
                 "--out", str(out)]) == 0
    assert "8 of 8 views" in capsys.readouterr().out
    assert read_intrinsics(out).fx == pytest.approx(TRUE[0, 0], rel=0.01)
    assert main(["vision", "calibrate", "--chessboard", str(tmp_path / "none")]) == 2
    assert "no images" in capsys.readouterr().err
