"""`mimir bench sim`: how fast the LeverPull environment steps, against raw MuJoCo, and how well
the kinematics (DH, FABRIK, Drake's reading of the model file) agree with MuJoCo."""

from __future__ import annotations

import time

import mujoco
import numpy as np

from models import omx, scene
from models.errors import InvalidValue
from sim.lever_pull import LeverPullEnv


def benchmark(steps: int = 4000, seed: int = 0, repeats: int = 5) -> dict:
    """Env steps per second with random actions, and raw mj_step calls replaying the same motion.

    The raw run starts from the env's state after reset and sets the same joint and gripper
    targets once per control period, so both simulate the same contacts over the same time. The
    two runs alternate `repeats` times and each figure is the median: on a shared machine a run's
    speed swings by a fifth from one second to the next, and a ratio of runs taken side by side
    swings less."""
    if steps < 1 or repeats < 1:
        raise InvalidValue(f"steps and repeats must be at least 1, got {steps} and {repeats}")
    runs = [_env_and_raw(steps, seed) for _ in range(repeats)]
    env_seconds = float(np.median([run["env_seconds"] for run in runs]))
    raw_seconds = float(np.median([run["raw_seconds"] for run in runs]))
    ratios = [run["raw_seconds"] / run["env_seconds"] for run in runs]
    substeps, period = runs[0]["substeps"], runs[0]["control_period"]
    raw_calls, simulated = steps * substeps, steps * period
    return {
        "env_steps": steps,
        "repeats": repeats,
        "env_steps_per_s": steps / env_seconds,
        "env_realtime_factor": simulated / env_seconds,
        "mj_step_calls": raw_calls,
        "mj_step_per_s": raw_calls / raw_seconds,
        "raw_realtime_factor": simulated / raw_seconds,
        "env_to_raw_ratio": float(np.median(ratios)),
        "env_to_raw_ratio_range": [min(ratios), max(ratios)],
        "substeps_per_env_step": substeps,
        "control_period_s": period,
    }


def _env_and_raw(steps: int, seed: int) -> dict:
    """One env run of `steps` random actions and the raw replay of its motion, each timed."""
    env = LeverPullEnv(max_episode_steps=steps)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    model, data = env.arm.model, env.arm.data
    start = (data.qpos.copy(), data.qvel.copy(), data.ctrl.copy(), data.time)
    targets = []
    begin = time.perf_counter()
    for action in actions:
        env.step(action)
        targets.append(data.ctrl.copy())
    env_seconds = time.perf_counter() - begin

    raw = mujoco.MjData(model)
    raw.qpos[:], raw.qvel[:], raw.ctrl[:], raw.time = start
    mujoco.mj_forward(model, raw)
    substeps = round(env.config.control_period / model.opt.timestep)
    begin = time.perf_counter()
    for ctrl in targets:
        raw.ctrl[:] = ctrl
        for _ in range(substeps):
            mujoco.mj_step(model, raw)
    raw_seconds = time.perf_counter() - begin
    env.close()
    return {"env_seconds": env_seconds, "raw_seconds": raw_seconds, "substeps": substeps,
            "control_period": env.config.control_period}


def kinematics_agreement(configurations: int = 1000, seed: int = 0) -> dict:
    """Worst tool-point differences (m) over random joint configurations within the limits."""
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant

    model = mujoco.MjModel.from_xml_path(str(scene.RIG_XML))
    data = mujoco.MjData(model)
    plant = MultibodyPlant(0.0)
    with scene.quiet_drake_parser():
        Parser(plant).AddModels(str(scene.RIG_XML))
    plant.Finalize()
    context = plant.CreateDefaultContext()
    joints = [plant.GetJointByName(name) for name in scene.ARM_JOINTS]
    tool_body, tool_offset = scene.site_offset(scene.TOOL_SITE)
    dh, drake, ik = 0.0, 0.0, 0.0
    for q in np.random.default_rng(seed).uniform(omx.LOWER, omx.UPPER, size=(configurations, 4)):
        data.qpos[:4] = q
        mujoco.mj_kinematics(model, data)
        truth = data.site(scene.TOOL_SITE).xpos
        for joint, angle in zip(joints, q):
            joint.set_angle(context, angle)
        drake_tool = plant.GetBodyByName(tool_body).EvalPoseInWorld(context).multiply(tool_offset)
        tool = omx.forward_kinematics(q)[:3, 3]
        solved = omx.inverse_kinematics(tool, omx.tool_pitch(q))
        dh = max(dh, float(np.linalg.norm(tool - truth)))
        drake = max(drake, float(np.linalg.norm(drake_tool - truth)))
        ik = max(ik, float(np.linalg.norm(omx.forward_kinematics(solved)[:3, 3] - tool)))
    return {"configurations": configurations, "dh_vs_mujoco_max_m": dh, "drake_vs_mujoco_max_m": drake,
            "ik_round_trip_max_m": ik}


def home_starts(episodes: int = 1000, seed: int = 0) -> dict:
    """Where LeverPull's starts from home put the tool (after the rig has settled): inside the operator
    workspace's inner cylinder, behind joint 1's axis, or outside the workspace at all."""
    env = LeverPullEnv(grip_chance=0.0)
    inner = behind = outside = 0
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        q = env.arm.state().q
        radius, ahead, _ = omx.tool_radius_and_ahead(q)
        inner += radius < omx.WORKSPACE_INNER_RADIUS
        behind += ahead < 0
        outside += not omx.tool_in_workspace(q)
    env.close()
    return {"episodes": episodes, "inside_inner_cylinder": inner / episodes, "behind_joint1_axis": behind / episodes,
            "outside_workspace": outside / episodes}


def format_table(figures: dict) -> str:
    rows = [
        ("env steps/s", f"{figures['env_steps_per_s']:.0f}"),
        ("env, x real time", f"{figures['env_realtime_factor']:.1f}"),
        ("raw mj_step calls/s", f"{figures['mj_step_per_s']:.0f}"),
        ("raw, x real time", f"{figures['raw_realtime_factor']:.1f}"),
        (f"env / raw (same simulated time), median of {figures['repeats']}",
         f"{figures['env_to_raw_ratio']:.3f} ({figures['env_to_raw_ratio_range'][0]:.3f}-"
         f"{figures['env_to_raw_ratio_range'][1]:.3f})"),
        ("mj_step calls per env step", f"{figures['substeps_per_env_step']}"),
    ]
    if "kinematics" in figures:
        k = figures["kinematics"]
        rows += [
            (f"DH FK vs MuJoCo, max over {k['configurations']}", f"{k['dh_vs_mujoco_max_m']:.2e} m"),
            ("Drake vs MuJoCo tool point, max", f"{k['drake_vs_mujoco_max_m']:.2e} m"),
            ("FABRIK IK round trip, max", f"{k['ik_round_trip_max_m']:.2e} m"),
        ]
    if "home_starts" in figures:
        h = figures["home_starts"]
        rows += [
            (f"starts from home ({h['episodes']}): tool in the inner cylinder", f"{100 * h['inside_inner_cylinder']:.1f} %"),
            ("  behind joint 1's axis", f"{100 * h['behind_joint1_axis']:.1f} %"),
            ("  outside the workspace at all", f"{100 * h['outside_workspace']:.1f} %"),
        ]
    width = max(len(name) for name, _ in rows)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)
