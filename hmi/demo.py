"""`mimir demo`: the thesis's cooperation challenge on the simulated rig with a scripted operator.

The operator is synthetic hand poses (hmi.synthetic) turned into MediaPipe-style landmarks each
frame, with a little tracking jitter, and passed through the real hand model, zones and state
machine: tilt the tool down, lower the arm, turn it away from the lever, stop, set the goal,
flip the hand; the loop aligns with the lever, moves to a start the agent knows, the agent pulls
the lever into the threshold, the bulb lights and the arm retracts.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hmi.ai import AiControl, Phase
from hmi.hand import Gesture
from hmi.loop import CooperationLoop, HandFrame, LoopSettings, Tick, state_name, visited
from hmi.rigs import Rig, sim_rig
from hmi.runlog import RunLog
from hmi.synthetic import POSES, HandPose, landmarks
from hmi.zones import Zone, zone_centre
from models import lever
from safety.filter import SafetyFilter, agent_filter
from sim.arm import SimArm
from sim.lever_pull import LeverPullConfig

CAMERA_SIZE = (640, 480)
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


def make_agent(model, choice: str, policy_path: Path | None):
    """The policy (shipped or given), or the scripted expert (planning with the rig's MuJoCo
    `model`); returns (agent, its name)."""
    from agent.policy import SHIPPED, Policy
    from sim.expert import ScriptedExpert

    path = policy_path or SHIPPED
    have_policy = path.with_suffix(".pt").exists()
    if choice == "policy" and not have_policy:
        raise ValueError(f"no policy at {path}.pt; train one with `mimir train` or use --agent expert")
    policy = Policy.load(path) if have_policy and choice != "expert" else None
    # auto takes a policy only if it learned through the safety filter it runs through here: one
    # trained without it leans on motions the filter forbids (swats the lever; seen failing 6/6)
    if choice == "policy" or (policy is not None and policy.meta.get("env_kwargs", {}).get("safety_filter")):
        return policy, f"policy {path}"
    return ScriptedExpert(model=model, action_scale=LeverPullConfig().action_scale), "scripted expert"


def build_loop(rig: Rig, agent: str = "auto", policy: Path | None = None) -> tuple[CooperationLoop, str]:
    """The cooperation loop on a rig, with the one safety filter configuration for both sources."""
    model = getattr(rig.arm, "model", None) or SimArm().model
    actor, agent_name = make_agent(model, agent, policy)
    settings = LoopSettings()
    safety = SafetyFilter(lever_base_x=rig.lever_x)
    # the agent's filter is the one LeverPull trains through: joint 1 held, no faster than its action scale
    agent_safety = agent_filter(rig.lever_x, LeverPullConfig().action_scale, settings.period)
    loop = CooperationLoop(rig.arm, rig.read_lever, AiControl(actor), safety, agent_safety,
                           clock=rig.clock, wait=rig.wait, settings=settings)
    return loop, agent_name


def build(lever_x: float | None = None, agent: str = "auto", policy: Path | None = None):
    """The simulated rig at home with the lever upright, and the cooperation loop driving it."""
    rig = sim_rig(lever_x)
    loop, agent_name = build_loop(rig, agent, policy)
    return rig.arm, loop, agent_name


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


def run(goal_deg: float = -45.0, lever_x: float | None = None, agent: str = "auto", policy: Path | None = None,
        seed: int = 0, on_tick=None, log_path: Path | None = None, rig: Rig | None = None) -> dict:
    """The challenge on `rig` (default: the simulated one); with `log_path`, every tick goes to that
    run log (MCAP) as it happens."""
    rig = rig or sim_rig(lever_x)
    loop, agent_name = build_loop(rig, agent, policy)
    began = time.perf_counter()
    ticks: list[Tick] = []
    log = RunLog(log_path) if log_path is not None else None
    try:
        for frame in scripted_frames(rig.clock, loop, goal_deg, np.random.default_rng(seed)):
            tick = loop.tick(frame)
            ticks.append(tick)
            if log is not None:
                log.write(tick, loop.ai.success)
            if on_tick:
                on_tick(tick, frame)
    finally:
        loop.stop()
        if log is not None:
            log.close()
        final = _final_angle(rig, ticks)
        rig.close()
    summary = summarise(ticks, goal_deg, final, loop.ai.success, agent_name)
    summary["wall_time_s"] = round(time.perf_counter() - began, 2)
    return summary


def _final_angle(rig: Rig, ticks: list[Tick]) -> float:
    """The lever's true angle on the simulated rig; on the real one, its last reading."""
    if hasattr(rig.arm, "lever_angle"):
        return float(rig.arm.lever_angle())
    readings = [t.lever.angle for t in ticks if t.lever is not None]
    return readings[-1] if readings else math.nan


def summarise(ticks: list[Tick], goal_deg: float, final_angle: float, success: bool, agent_name: str) -> dict:
    states = visited(state_name(t.state.value, t.ai_phase.value if t.ai_phase else None) for t in ticks)
    latency = np.array([t.report.solve_time for t in ticks]) * 1e3
    return {
        "success": bool(success and abs(final_angle - math.radians(goal_deg)) <= lever.SUCCESS_THRESHOLD),
        "goal_deg": goal_deg,
        "final_angle_deg": None if math.isnan(final_angle) else round(math.degrees(final_angle), 2),
        "states_visited": states,
        "collisions": int(sum(t.collisions > 0 for t in ticks)),
        "interventions": int(sum(t.report.intervened for t in ticks)),
        "backup_used": int(sum(t.report.backup_used for t in ticks)),
        "min_clearance_m": round(float(min(t.report.min_clearance for t in ticks)), 4),
        "bulb_lit": bool(any(t.bulb for t in ticks)),
        "duration_s": round(ticks[-1].time - ticks[0].time + 0.05, 2) if ticks else 0.0,
        "ticks": len(ticks),
        "filter_ms_p50": round(float(np.percentile(latency, 50)), 3) if ticks else 0.0,
        "filter_ms_p99": round(float(np.percentile(latency, 99)), 3) if ticks else 0.0,
        "agent": agent_name,
    }
