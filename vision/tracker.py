"""The lever as the agent's own eyes follow it through a task.

The end-effector camera sees the markers only from a distance: once the gripper holds the handle
it sees the handle's side (0 of 1,600 steps of held pulls showed a marker). So the tracker uses
the camera whenever it finds the markers; while the gripper holds the handle, the handle turns
with the gripper about the hinge the camera last saw, and the angle follows from the arm's
kinematics (models.lever.held_lever_angle); otherwise it keeps the last reading, whose timestamp
says how old it is. The original reused its last detection the whole time.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from models import ArmState, LeverReading
from models.lever import held_lever_angle
from vision.estimator import LeverEstimator


@dataclass
class LeverTracker:
    estimator: LeverEstimator = field(default_factory=LeverEstimator)
    last: LeverReading | None = None
    seen_frames: int = 0  # readings from the camera
    held_frames: int = 0  # readings from the grip

    def reset(self) -> None:
        """A new task: nothing seen yet."""
        self.last = self.estimator.last = None
        self.seen_frames = self.held_frames = 0

    def update(self, image: np.ndarray | None, state: ArmState) -> LeverReading | None:
        """The lever after this frame; `image` None when the camera cannot show a marker."""
        seen = None if image is None else self.estimator.estimate(image, state)
        if seen is not None and seen.timestamp == state.timestamp:
            self.seen_frames += 1
            self.last = seen
        elif self.last is not None:
            angle = held_lever_angle(state.q, state.gripper, self.last.position, self.last.angle)
            if angle is not None:
                self.held_frames += 1
                self.last = replace(self.last, angle=angle, timestamp=state.timestamp)
        return self.last
