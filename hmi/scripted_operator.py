"""The scripted operator of `mimir demo`: synthetic hand poses (hmi.synthetic) turned into
MediaPipe-style landmarks each frame, with a little tracking jitter, which pass through the real
hand model, zones and state machine: tilt the tool down, lower the arm, turn it away from the
lever, stop, set the goal, flip the hand; AI control then aligns with the lever, moves to a start
the agent knows, the agent pulls the lever into the threshold, the bulb lights and the arm
retracts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hmi.ai import Phase
from hmi.camera import OPERATOR_IMAGE
from hmi.hand import Gesture
from hmi.loop import CooperationLoop, HandFrame
from hmi.synthetic import POSES, HandPose, landmarks
from hmi.zones import Zone, zone_centre

CAMERA_SIZE = OPERATOR_IMAGE  # the scripted operator's frames, as the operator camera's
JITTER = 0.0007  # normalized image units (about half a pixel at 640 x 480) of frame-to-frame landmark wobble


@dataclass(frozen=True)
class OperatorStep:
    what: str
    pose: HandPose | None  # None: no hand in view
    zone: Zone = Zone.MISC
    duration: float = 1.0  # s (for the hand-over: the longest it is held)
    distance: float = 0.6  # m from the operator camera
    hand_over: bool = False  # hold until AI control is done


def challenge() -> list[OperatorStep]:
    return [
        OperatorStep("no hand", None, duration=0.5),
        OperatorStep("tilt the tool down", POSES[Gesture.TILT_DOWN], duration=1.0),
        OperatorStep("lower the arm (hand far from the camera)", POSES[Gesture.MOVE_HEIGHT], duration=1.5,
                     distance=0.70),
        OperatorStep("turn away from the lever", POSES[Gesture.UNGRIP], Zone.TURN_RIGHT, duration=1.5),
        OperatorStep("stop", POSES[Gesture.STOP], duration=0.5),
        OperatorStep("flip the hand: AI control", POSES[Gesture.FLIP_HAND], duration=40.0, hand_over=True),
        OperatorStep("no hand", None, duration=0.5),
    ]


def scripted_frames(clock, loop: CooperationLoop, goal_deg: float, rng: np.random.Generator):
    """The scripted operator, one camera frame per tick; sets the goal before the hand-over and
    ends the hand-over when AI control is done."""
    width, height = CAMERA_SIZE
    for step in challenge():
        if step.hand_over:
            loop.set_goal(math.radians(goal_deg))
        end = clock() + step.duration
        while clock() < end - 1e-9:
            hand = None
            if step.pose is not None:
                hand = landmarks(step.pose, tuple(zone_centre(step.zone, width, height)), step.distance, width, height)
                hand = type(hand).from_arrays(hand.landmarks + rng.normal(0, JITTER, hand.landmarks.shape),
                                              hand.world, hand.handedness)
            yield HandFrame(hand, clock(), width, height)
            if step.hand_over and loop.ai.phase in (Phase.DONE, Phase.TIMED_OUT):
                break
