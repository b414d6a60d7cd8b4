"""The two rigs the cooperation loop drives: the simulated one (time moves when the loop waits) and
the real OpenManipulator-X (Dynamixel bus, potentiometer over UDP, wall-clock time)."""

from __future__ import annotations

import contextlib
import math
import sys
import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from models import Arm, LeverReading, LeverSource, SimulatedArm, omx, scene, task
from models.errors import DeviceFault, InvalidValue
from models.workspace import EMPTY, Workspace
from rig.control_table import BAUDRATE

SILENCE_REPORTED = 3.0  # s of a silent lever before the session says why, and between two reports


@dataclass
class Rig:
    arm: Arm
    read_lever: Callable[[], LeverReading | None]
    clock: Callable[[], float]
    wait: Callable[[float], None]
    lever_x: float  # m, the lever hinge's x (the filter's model needs it)
    view: Callable[[], np.ndarray | None]  # an image of the rig for the panel (the simulator's), or None
    close: Callable[[], None]
    simulated: SimulatedArm | None = None  # the same arm, on the simulated rig: what only a simulator knows
    workspace: Workspace = EMPTY  # the obstacles standing around it
    varied: object | None = None  # how a simulated rig differs from the model (sim.variation.DrawnRig), if it does


def sim_rig(lever_x: float | None = None, lever_source: str = LeverSource.MEASURED.value,
            workspace: Workspace = EMPTY, varied=None) -> Rig:
    """The simulated rig among the workspace's obstacles; its lever read by the potentiometer or,
    `lever_source` "vision", by the lever camera. `varied` (a sim.variation.DrawnRig): a rig that
    differs from the model so, its lever's hinge off from `lever_x` and its potentiometer off too."""
    from sim.arm import RESET_REST, SimArm
    from sim.variation import DelayedArm

    told_x = float(scene.lever_base_position()[0] if lever_x is None else lever_x)
    true_x = told_x if varied is None else varied.lever_x(told_x)
    arm = SimArm(lever_base_x=true_x, workspace=workspace)
    if varied is not None:
        arm.vary(varied)
    arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], 0.0)
    arm.advance(RESET_REST)
    read_lever = lambda: arm.lever_reading(LeverSource.MEASURED)  # noqa: E731
    if varied is not None:
        read_lever = lambda: varied.as_told(arm.lever_reading(LeverSource.MEASURED), told_x)  # noqa: E731
    if lever_source == LeverSource.VISION.value:
        from mimir.sim_vision import LeverCameraLever

        camera = LeverCameraLever()
        read_lever = lambda: camera.read(arm, None)  # noqa: E731
    commanded = arm if varied is None or not varied.latency_steps else DelayedArm(arm, varied.latency_steps)
    return Rig(commanded, read_lever, lambda: arm.time, arm.advance,
               told_x, lambda: arm.render(scene.OPERATOR_CAMERA, 320, 240), arm.close, simulated=arm,
               workspace=workspace, varied=varied)


class Pacer:
    """Waits out the rest of each control period on the wall clock: ticks a period apart however long
    each one's work took, as long as it took less than a period; a late tick is not made up (the next
    starts at once, and the periods count on from it)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        self.clock, self.sleep = clock, sleep
        self._next: float | None = None

    def __call__(self, period: float) -> None:
        now = self.clock()
        self._next = now + period if self._next is None else max(self._next + period, now)
        self.sleep(self._next - now)


class SilenceReport:
    """Says why the lever is silent (`why()`, to `warn`) once it has been for SILENCE_REPORTED s, and
    again every SILENCE_REPORTED s while it lasts."""

    def __init__(self, why: Callable[[], str], warn: Callable[[str], None], clock=time.monotonic):
        self.why, self.warn, self.clock = why, warn, clock
        self._since: float | None = None
        self._reported = -math.inf

    def __call__(self, silent: bool) -> None:
        now = self.clock()
        if not silent:
            self._since = None
            return
        self._since = now if self._since is None else self._since
        if now - self._since >= SILENCE_REPORTED and now - self._reported >= SILENCE_REPORTED:
            self._reported = now
            self.warn(f"lever silent for {now - self._since:.0f} s: {self.why()}")


def _to_stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


BUS_CYCLE_SHARE = 0.5  # of the control period a bus cycle may take: the filter and the cameras need the rest
BUS_CYCLES_TIMED = 10  # the first cycles of a session, timed (half a second on a healthy bus, at most)


def check_bus_cycle(arm: Arm, port: str, period: float = task.CONTROL_PERIOD) -> float:
    """The arm's bus cycle (a hold: a state read and the goals written), timed over the session's
    first cycles; one DeviceFault when its median takes more than BUS_CYCLE_SHARE of the control
    period. The median cycle (s)."""
    times = []
    for _ in range(BUS_CYCLES_TIMED):
        began = time.perf_counter()
        arm.stop()
        times.append(time.perf_counter() - began)
    cycle = float(np.median(times))
    if cycle > BUS_CYCLE_SHARE * period:
        from rig.dynamixel import latency_advice

        advice = latency_advice(port) or ("check the USB adapter's latency timer (mimir rig check) and the "
                                          "bus's baud rate")
        raise DeviceFault(f"a bus cycle on {port} takes {cycle * 1e3:.0f} ms, more than {BUS_CYCLE_SHARE:.0%} of the "
                          f"{period * 1e3:.0f} ms control period: {advice}")
    return cycle


def omx_rig(port: str, baudrate: int = BAUDRATE, lever_port: int | None = None,
            lever_x: float | None = None, lever_bind: str = "0.0.0.0", lever_allow: tuple[str, ...] = (),
            key=None, insecure: bool = False, workspace: Workspace = EMPTY,
            warn: Callable[[str], None] = _to_stderr, lever_camera=None) -> Rig:
    """The real arm on `port`, the lever potentiometer heard on UDP `lever_bind`:`lever_port` (from
    `lever_allow` only, if given; authenticated by `key`); why the lever is silent, if it is, to `warn`.
    The potentiometer gives the angle only; the hinge's position is where the rig's lever stands
    (`lever_x`). With `lever_camera` (a mimir.rig_vision.LeverCameraSetup), the lever is read by that
    camera instead, angle and hinge."""
    from rig.dynamixel import DynamixelArm

    hinge = scene.lever_base_position().copy()
    if lever_x is not None:
        hinge[0] = scene.check_lever_base_x(lever_x)
    link = dict(allowed_senders=list(lever_allow) or None, key=key, insecure=insecure)
    if lever_camera is None:
        from rig.lever_link import LeverReceiver

        LeverReceiver.check(lever_bind, **link)  # before the arm is touched
    arm = DynamixelArm(port, baudrate)
    try:
        check_bus_cycle(arm, port)
        if lever_camera is None:
            read_lever, close_lever = _potentiometer(lever_bind, lever_port, link, hinge, warn)
        else:
            from mimir.rig_vision import LeverCamera

            camera = LeverCamera(lever_camera, warn=warn)
            read_lever, close_lever = camera.read_lever, camera.close
    except BaseException:
        arm.close()
        raise
    closing = contextlib.ExitStack()  # each closed whatever the one before raised: the lever's, then the arm
    closing.callback(arm.close)
    closing.callback(close_lever)
    return Rig(arm, read_lever, time.monotonic, Pacer(), float(hinge[0]), lambda: None, closing.close,
               workspace=workspace)


def _potentiometer(lever_bind: str, lever_port: int | None, link: dict, hinge: np.ndarray,
                   warn: Callable[[str], None]) -> tuple[Callable[[], LeverReading | None], Callable[[], None]]:
    """(read, close) of the lever sensor's link: its readings placed at the rig's hinge."""
    from rig.lever_link import PORT, LeverReceiver

    receiver = LeverReceiver((lever_bind, PORT if lever_port is None else lever_port), **link)
    silent = SilenceReport(receiver.why_silent, warn)

    def read_lever() -> LeverReading | None:
        reading = receiver.latest()
        silent(reading is None)
        return None if reading is None else replace(reading, position=hinge.copy())

    return read_lever, receiver.close


def open_rig(options) -> Rig:
    """The rig a session's options (mimir.session.SessionOptions) name: "sim", the simulated rig;
    "omx", the real arm; among the obstacles of the options' scene, checked before the arm is touched."""
    from mimir import scenes

    workspace, lever_x = scenes.load(options.scene, options.lever_x)
    if options.rig == "omx":
        if not options.port:
            raise InvalidValue("--rig omx needs --port, the arm's serial port (e.g. /dev/ttyUSB0)")
        camera = None
        if options.lever_source == LeverSource.VISION.value:
            from mimir.rig_vision import load_setup

            camera = load_setup(options.lever_camera, options.lever_camera_calibration, options.lever_camera_pose)
        return omx_rig(options.port, options.baudrate, options.lever_port, lever_x, options.lever_bind,
                       options.lever_allow, options.key, options.insecure, workspace, lever_camera=camera)
    if options.rig != "sim":
        raise InvalidValue(f"rig {options.rig!r} is not 'sim' or 'omx'")
    varied = None
    if options.variation:
        from sim.variation import WIDE

        varied = WIDE.draw(np.random.default_rng(options.seed))
    return sim_rig(lever_x, options.lever_source, workspace, varied)
