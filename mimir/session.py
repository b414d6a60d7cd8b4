"""The session runner: a rig (simulated or real), the cooperation loop on it with the agent and the
two safety filters, and its run log, opened together and always closed together. `mimir demo`,
`mimir panel` and the loop benchmarks all run through it, so every run writes its log and every
rig option means the same headless or with the panel.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from hmi.ai import AiControl
from hmi.loop import CooperationLoop, HandFrame, LoopSettings, Tick
from hmi.runlog import RunLog, claim
from mimir.rigs import Rig, open_rig
from models import LeverSource, task
from models.errors import InvalidValue, check_fields
from rig.control_table import BAUDRATE
from safety.filter import SafetyFilter, agent_filter

AGENTS = ("auto", "policy", "expert")  # who acts in AI control
LOOP_LEVER_SOURCES = (LeverSource.MEASURED.value, LeverSource.VISION.value)  # the potentiometer, the lever camera


@dataclass(frozen=True)
class SessionOptions:
    """Everything a session is opened with; the command line is made from these fields."""

    rig: str = "sim"  # "sim" or "omx" (the real arm)
    port: str | None = None  # the real arm's serial port
    baudrate: int = BAUDRATE
    lever_port: int | None = None  # UDP port the lever sensor sends to (default: the link's)
    lever_bind: str = "0.0.0.0"  # the address the lever link listens on
    lever_allow: tuple[str, ...] = ()  # the lever sensor's addresses (none: any sender with the key)
    key: Path | None = None  # the lever link's shared key (mimir lever-sensor keygen)
    insecure: bool = False  # take unauthenticated lever readings from off this machine
    lever_x: float | None = None  # m, the lever hinge's x on the rig
    scene: Path | None = None  # the obstacles standing around the rig (a scene file, models.workspace)
    lever_source: str = LeverSource.MEASURED.value  # what the loop reads the lever by: the potentiometer or the lever camera
    lever_camera: str | None = None  # the real rig's lever camera (hmi.camera.open_camera's names)
    lever_camera_calibration: Path | None = None  # its intrinsics (mimir vision calibrate); a RealSense has its own
    lever_camera_pose: Path | None = None  # its pose in the world (mimir vision locate-lever-camera)
    agent: str = "auto"
    policy: Path | None = None  # a saved policy instead of the shipped one
    goal_deg: float = -45.0
    seed: int = 0
    run_dir: Path | None = None  # where the run log goes (default runs/<kind>-TIME)
    variation: bool = False  # the simulated rig varied as a built one may be (sim.variation.WIDE), drawn from the seed
    live: int | None = None  # serve the run live to Foxglove on this WebSocket port (0: any free one)

    def __post_init__(self) -> None:
        check_fields(self, "session option")
        if self.rig not in ("sim", "omx"):
            raise InvalidValue(f"rig {self.rig!r} is not 'sim' or 'omx'")
        if self.rig == "omx" and not self.port:
            raise InvalidValue("--rig omx needs --port, the arm's serial port (e.g. /dev/ttyUSB0)")
        if self.rig == "omx" and self.variation:
            raise InvalidValue("--variation varies the simulated rig; the real arm varies by itself")
        if self.lever_source not in LOOP_LEVER_SOURCES:
            raise InvalidValue(f"lever source {self.lever_source!r} is not one of {', '.join(LOOP_LEVER_SOURCES)}")
        camera_given = self.lever_camera is not None
        if self.rig == "omx" and (self.lever_source == LeverSource.VISION.value) != camera_given:
            raise InvalidValue("on the real rig --lever-source vision and --lever-camera DEVICE go together: the "
                               "lever camera is read only when the lever is read by vision")
        if self.rig == "sim" and (camera_given or self.lever_camera_calibration or self.lever_camera_pose):
            raise InvalidValue("--lever-camera and its calibration and pose are the real rig's (--rig omx): the "
                               "simulated rig renders its own lever camera")
        if self.agent not in AGENTS:
            raise InvalidValue(f"agent {self.agent!r} is not one of {', '.join(AGENTS)}")
        if self.lever_port is not None and not 0 <= self.lever_port <= 65535:
            raise InvalidValue(f"--lever-port {self.lever_port} is not a UDP port; give one from 0 to 65535")
        if self.seed < 0:
            raise InvalidValue(f"seed must be a whole number >= 0, got {self.seed}")
        if not math.isfinite(self.goal_deg):
            raise InvalidValue(f"goal {self.goal_deg} deg is not a number; give degrees within the lever's range")


def make_agent(planning_model: Callable[[], object], choice: str, policy_path: Path | None):
    """The policy (shipped or given), or the scripted expert (planning on the MuJoCo model
    `planning_model()` gives, asked for only when the expert is chosen); returns (agent, its name)."""
    from agent.policy import SHIPPED, Policy, policy_files
    from sim.expert import ScriptedExpert

    path = policy_path or SHIPPED
    have_policy = policy_files(path)[0].exists()
    if choice == "policy" and not have_policy:
        raise InvalidValue(f"no policy at {path}.pt; train one with `mimir train` or use --agent expert")
    policy = Policy.load(path) if have_policy and choice != "expert" else None
    # auto takes a policy only if it learned through the safety filter it runs through here: one
    # trained without it leans on motions the filter forbids (swats the lever; seen failing 6/6)
    if choice == "policy" or (policy is not None and policy.meta.get("env_kwargs", {}).get("safety_filter")):
        return policy, f"policy {path}"
    return ScriptedExpert(model=planning_model(), action_scale=task.ACTION_SCALE), "scripted expert"


def build_loop(rig: Rig, agent: str = "auto", policy: Path | None = None) -> tuple[CooperationLoop, str]:
    """The cooperation loop on a rig, with the operator's filter and the agent's (the one LeverPull
    trains through: joint 1 held, no faster than its action scale)."""
    from sim.arm import rig_model

    # the expert plans on the simulated rig's own model; on the real rig, on the model of the rig file
    actor, agent_name = make_agent(lambda: rig.simulated.model if rig.simulated else rig_model(rig.workspace), agent,
                                   policy)
    settings = LoopSettings()
    safety = SafetyFilter(lever_base_x=rig.lever_x, workspace=rig.workspace)
    agent_safety = agent_filter(rig.lever_x, task.ACTION_SCALE, settings.period, workspace=rig.workspace)
    collisions = (lambda: len(rig.simulated.collisions())) if rig.simulated else None
    loop = CooperationLoop(rig.arm, rig.read_lever, AiControl(actor), safety, agent_safety,
                           clock=rig.clock, wait=rig.wait, settings=settings, collisions=collisions)
    return loop, agent_name


def live_view(port: int | None, topics: tuple[str, ...] | None = None):
    """A live view on `port` (hmi.live) of the run log's topics, or of `topics` only; None without a port."""
    if port is None:
        return None
    from hmi.live import LiveView
    from hmi.runlog import schemas

    view = LiveView({t: s for t, s in schemas().items() if topics is None or t in topics}, port)
    print(f"live view: in Foxglove, open connection ws://127.0.0.1:{view.port}", flush=True)
    return view


def default_run_dir(kind: str) -> Path:
    """runs/KIND-DATE-TIME, made here so that it is this run's alone: a second run in the same
    second gets KIND-DATE-TIME-2, and so on."""
    stamp = Path("runs") / time.strftime(f"{kind}-%Y%m%d-%H%M%S")
    stamp.parent.mkdir(parents=True, exist_ok=True)
    for number in itertools.count(1):
        folder = stamp if number == 1 else stamp.with_name(f"{stamp.name}-{number}")
        try:
            folder.mkdir()
            return folder
        except FileExistsError:
            continue


class Session:
    """Open with `Session(options)`, feed it camera frames with `tick`, `close()` it (or use `with`):
    the arm is held, the log closed and the rig released on every way out."""

    def __init__(self, options: SessionOptions, kind: str = "demo"):
        self.options = options
        self.run_dir = options.run_dir or default_run_dir(kind)
        self.log_path = self.run_dir / "run.mcap"
        self.ticks: list[Tick] = []
        self.began = time.perf_counter()
        self.outcome: dict | None = None  # the run's verdict, written into its log as it closes
        self._closed = False
        log_file = claim(self.log_path)  # before the rig opens: a folder in use is refused with the arm untouched
        try:
            self.rig = open_rig(options)
        except BaseException:
            self._give_up(log_file)
            raise
        try:
            self.loop, self.agent_name = build_loop(self.rig, options.agent, options.policy)
            self.loop.set_goal(math.radians(options.goal_deg))
            self.log = RunLog(self.log_path, self.rig.workspace.table(), log_file, live_view(options.live),
                              None if self.rig.varied is None else self.rig.varied.table())
        except BaseException:
            self._give_up(log_file)
            self.rig.close()
            raise

    def _give_up(self, log_file) -> None:
        """A session that did not start leaves no log: the file it claimed is still empty."""
        self.log_path.unlink(missing_ok=True)
        log_file.close()

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *_) -> None:
        self.close()

    def scripted_frames(self):
        """The demo's scripted operator, frame by frame (hmi.scripted_operator)."""
        from hmi.scripted_operator import scripted_frames

        return scripted_frames(self.rig.clock, self.loop, self.options.goal_deg,
                               np.random.default_rng(self.options.seed))

    def tick(self, frame: HandFrame, estimate=None) -> Tick:
        """One control tick on this camera frame; logged before it is returned."""
        return self.record(self.loop.tick(frame), estimate)

    def record(self, tick: Tick, estimate=None) -> Tick:
        """Log a tick the loop made (a benchmark times `loop.tick` alone, then records it)."""
        self.ticks.append(tick)
        self.log.write(tick, self.loop.ai.let_go, estimate)
        return tick

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.loop.stop()
        finally:
            try:
                if self.ticks and not self.log.failed:
                    final, judged_on = self._final_angle()
                    self.outcome = self.log.write_outcome(self.ticks[-1].time, final, judged_on, self.loop.goal,
                                                          self.agent_name)
            finally:
                try:
                    self.log.close()
                finally:
                    self.rig.close()

    def _final_angle(self) -> tuple[float, str]:
        """The lever's true angle on the simulated rig; on the real one, its last reading."""
        if self.rig.simulated is not None:
            return float(self.rig.simulated.lever_angle()), "the simulator's true lever angle"
        readings = [t.lever.angle for t in self.ticks if t.lever is not None]
        return (readings[-1] if readings else math.nan), "the last lever reading"

    def summary(self) -> dict:
        """The run summary of its log (hmi.report.summary, as `mimir report` gives it), and the time it took."""
        from hmi.report import load, summary

        figures = summary(load(self.log_path))
        figures["wall_time_s"] = round(time.perf_counter() - self.began, 2)
        figures["run_log"] = str(self.log_path)
        return figures


def run_demo(options: SessionOptions, on_tick=None) -> dict:
    """The cooperation challenge with the scripted operator, headless; its summary."""
    with Session(options, "demo") as session:
        for frame in session.scripted_frames():
            tick = session.tick(frame)
            if on_tick:
                on_tick(tick, frame)
    return session.summary()
