"""The user's workspace as the commands take it: a scene file read and checked before anything
moves (models.workspace for its form, sim.arm for obstacles in the arm's or the lever's way)."""

from __future__ import annotations

from pathlib import Path

from models import scene
from models.errors import InvalidValue
from models.workspace import EMPTY, Workspace, read_scene


def load(path: Path | None, lever_x: float | None = None) -> tuple[Workspace, float | None]:
    """The scene at `path` (none: the rig as it is) and the lever's x in force: `lever_x` if given (it
    must then agree with the scene's), else the scene's. Refused in one line if an obstacle stands in
    the arm's or the lever's way."""
    from sim.arm import check_workspace

    if path is None:
        return EMPTY, lever_x
    workspace = read_scene(path)
    if lever_x is not None and workspace.lever_x is not None and abs(lever_x - workspace.lever_x) > 1e-9:
        raise InvalidValue(f"--lever-x {lever_x} m and the scene's lever_x {workspace.lever_x} m disagree; give one")
    lever_x = workspace.lever_x if lever_x is None else lever_x
    xs = [lever_x] if lever_x is not None else [scene.lever_base_position()[0]]
    check_workspace(workspace, xs)
    return workspace, lever_x
