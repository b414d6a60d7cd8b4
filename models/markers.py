"""The lever's ArUco markers (shared/FACTS.md §4), drawn by OpenCV from its dictionary.

`python -m models.markers` writes the cube textures that models/rig.xml uses (the marker on one
face, white on the other five) and the printable sheet at true scale (A4 at 300 dpi: markers 0, 1
and 3 as they are stacked on the handle's face toward the arm, marker 5 on its 52 mm plate for
the lever camera, marker 6 on its 68 mm plate for locating that camera, and a 100 mm bar to check
the printer's scale). tests/models check that the
files in the repository are exactly what this code draws.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

DICTIONARY = cv2.aruco.DICT_6X6_250
MARKER_IDS = (0, 1, 3)  # the end-effector camera's, on the handle's face toward the arm
MARKER_SIZE = 0.0245  # m, the black square's side
HINGE_MARKER_ID = 5  # the lever camera's, on the handle's side, centred on the hinge
HINGE_MARKER_SIZE = 0.040  # m
HINGE_PLATE_SIZE = 0.052  # m, the white plate it is printed on
CALIBRATION_MARKER_ID = 6  # fixed on the lever base, for locating the lever camera
CALIBRATION_MARKER_SIZE = 0.060  # m
CALIBRATION_PLATE_SIZE = 0.068  # m
MARKER_STACK_BOTTOMS = {3: 0.0, 1: 0.026, 0: 0.052}  # m, each marker's lower edge up the handle (FACTS §4)
SHEET_DPI = 300
SHEET_SIZE = (0.210, 0.297)  # m, A4
TEXTURE_IDS = (*MARKER_IDS, HINGE_MARKER_ID, CALIBRATION_MARKER_ID)
ASSETS = Path(__file__).parent / "assets"

FACE_PIXELS = 240  # 8 cells of the 6x6 marker with its border: 30 px a cell
# MuJoCo's cube layout for these textures: gridsize 3x4, layout ".U..LFRB.D.."; L is the -X face.
_GRID_ROWS, _GRID_COLS = 3, 4
_MARKER_CELL = (1, 0)  # (row, column) of "L"


def marker_image(marker_id: int) -> np.ndarray:
    """The marker as a grey image: black square with its 1-cell black border, no white margin."""
    dictionary = cv2.aruco.getPredefinedDictionary(DICTIONARY)
    return cv2.aruco.generateImageMarker(dictionary, marker_id, FACE_PIXELS, borderBits=1)


def cube_texture(marker_id: int) -> np.ndarray:
    """The cube texture for one marker geom, RGB."""
    grid = np.full((_GRID_ROWS * FACE_PIXELS, _GRID_COLS * FACE_PIXELS), 255, np.uint8)
    row, col = _MARKER_CELL
    # MuJoCo shows the L face turned a quarter turn counter-clockwise; pre-turn it so the marker's
    # first corner comes out top-left as seen from the arm.
    face = cv2.rotate(marker_image(marker_id), cv2.ROTATE_90_CLOCKWISE)
    grid[row * FACE_PIXELS:(row + 1) * FACE_PIXELS, col * FACE_PIXELS:(col + 1) * FACE_PIXELS] = face
    return cv2.cvtColor(grid, cv2.COLOR_GRAY2RGB)


def texture_path(marker_id: int) -> Path:
    return ASSETS / f"aruco_{marker_id}.png"


def write_textures() -> list[Path]:
    ASSETS.mkdir(exist_ok=True)
    paths = []
    for marker_id in TEXTURE_IDS:
        path = texture_path(marker_id)
        cv2.imwrite(str(path), cv2.cvtColor(cube_texture(marker_id), cv2.COLOR_RGB2BGR))
        paths.append(path)
    return paths


def _px(metres: float) -> int:
    return round(metres / 0.0254 * SHEET_DPI)


def sheet() -> np.ndarray:
    """The printable sheet, grey, at SHEET_DPI."""
    page = np.full((_px(SHEET_SIZE[1]), _px(SHEET_SIZE[0])), 255, np.uint8)
    left, top = _px(0.025), _px(0.025)

    def place(marker_id: int, size: float, x: int, y: int) -> None:
        side = _px(size)
        page[y:y + side, x:x + side] = cv2.resize(marker_image(marker_id), (side, side), interpolation=cv2.INTER_NEAREST)

    def label(text: str, x: int, y: int) -> None:
        cv2.putText(page, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 1.0, 0, 2, cv2.LINE_AA)

    stack_top = MARKER_STACK_BOTTOMS[0] + MARKER_SIZE
    for marker_id, bottom in MARKER_STACK_BOTTOMS.items():  # as on the handle: id 0 on top
        place(marker_id, MARKER_SIZE, left, top + _px(stack_top - bottom - MARKER_SIZE))
        label(f"id {marker_id}, {MARKER_SIZE * 1e3:.1f} mm", left + _px(MARKER_SIZE) + _px(0.005),
              top + _px(stack_top - bottom - MARKER_SIZE / 2))
    from models import scene

    lowest = scene.frame_of("geom", "aruco_3")[1][2] - MARKER_SIZE / 2
    label(f"on the handle's face toward the arm, 1.5 mm apart, id 3's lower edge {lowest * 1e3:.1f} mm above the hinge axis",
          left, top + _px(stack_top) + _px(0.008))
    plate_x, plate_y = left, top + _px(stack_top) + _px(0.02)
    plate = _px(HINGE_PLATE_SIZE)
    cv2.rectangle(page, (plate_x, plate_y), (plate_x + plate, plate_y + plate), 0, 1)  # cut line
    margin = (plate - _px(HINGE_MARKER_SIZE)) // 2
    place(HINGE_MARKER_ID, HINGE_MARKER_SIZE, plate_x + margin, plate_y + margin)
    label(f"id {HINGE_MARKER_ID}, {HINGE_MARKER_SIZE * 1e3:.0f} mm on a {HINGE_PLATE_SIZE * 1e3:.0f} mm plate: "
          "a dial on the hinge axle,", plate_x + plate + _px(0.005), plate_y + plate // 2)
    label("centred on the hinge axis, for the lever camera", plate_x + plate + _px(0.005), plate_y + plate // 2 + _px(0.006))
    plate_y += plate + _px(0.01)
    plate = _px(CALIBRATION_PLATE_SIZE)
    cv2.rectangle(page, (plate_x, plate_y), (plate_x + plate, plate_y + plate), 0, 1)
    margin = (plate - _px(CALIBRATION_MARKER_SIZE)) // 2
    place(CALIBRATION_MARKER_ID, CALIBRATION_MARKER_SIZE, plate_x + margin, plate_y + margin)
    label(f"id {CALIBRATION_MARKER_ID}, {CALIBRATION_MARKER_SIZE * 1e3:.0f} mm on a {CALIBRATION_PLATE_SIZE * 1e3:.0f} mm "
          "plate: on the lever base's", plate_x + plate + _px(0.005), plate_y + plate // 2)
    label("bracket, for locating the lever camera", plate_x + plate + _px(0.005), plate_y + plate // 2 + _px(0.006))
    bar_y = plate_y + plate + _px(0.015)
    page[bar_y:bar_y + _px(0.002), left:left + _px(0.1)] = 0
    label("100 mm: measure it to check the print's scale", left, bar_y + _px(0.01))
    return page


def sheet_path() -> Path:
    return ASSETS / "markers_sheet.png"


def write_sheet() -> Path:
    from PIL import Image  # the sheet's dpi goes into the PNG, which OpenCV does not write

    Image.fromarray(sheet()).save(sheet_path(), dpi=(SHEET_DPI, SHEET_DPI), optimize=True)
    return sheet_path()


if __name__ == "__main__":
    for written in [*write_textures(), write_sheet()]:
        print(written)
