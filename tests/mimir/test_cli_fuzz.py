"""Every subcommand with random and malformed arguments: it exits 0, 1 or 2 with at most one line on
stderr, never a traceback. A command that takes its arguments and runs longer than RUN_SECONDS is
interrupted (it accepted them); its clean-up runs as on Ctrl-C."""

import argparse
import contextlib
import importlib
import io
import os
import signal

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st

from mimir.cli import main, parser

# Everything the commands import, imported now: an interrupt that lands inside an import leaves a
# half-made module behind for every later example.
for _module in ("sympy.printing", "torch.utils._sympy.functions", "torch._dynamo", "torch.optim", "torch.distributions",
                "stable_baselines3", "casadi", "cv2", "mediapipe", "ray",
                "PySide6.QtWidgets", "matplotlib.pyplot", "mimir.bench.agent", "mimir.bench.safety", "mimir.bench.sim",
                "mimir.bench.vision", "mimir.bench.hmi", "mimir.bench.rig", "mimir.bench.expert", "mimir.bench.lever_link",
                "mimir.bench.robustness", "mimir.datasets", "pyarrow.parquet", "mimir.ros2_bridge", "rclpy",
                "sensor_msgs.msg", "std_msgs.msg", "trajectory_msgs.msg", "hmi.live", "foxglove",
                "mimir.gui",
                "mimir.envs", "agent.train", "hmi.report", "hmi.camera", "hmi.tracking", "safety.reference",
                "safety.wrapper", "vision.calibration", "rig.dynamixel", "rig.lever_link", "sim.expert"):
    importlib.import_module(_module)


def _warm_up_torch() -> None:
    """One optimiser step: torch imports more on its first (dynamo, sympy) than `import torch` does."""
    import torch

    net = torch.nn.Linear(2, 2)
    optimiser = torch.optim.Adam(net.parameters())
    net(torch.zeros(2)).sum().backward()
    optimiser.step()


_warm_up_torch()


def _warm_up_the_filter() -> None:
    """One filtered step and one QP solve: the filter's compiled kernels are made on first use, and an
    interrupt inside numba's compiler could leave its state half made for every later example."""
    from models import ArmState, Command, omx
    from models.types import CommandSource
    from safety.filter import SafetyFilter, required_clearance

    guard = SafetyFilter(lever_base_x=0.25)
    q = np.array([0.0, 0.9, 0.3, 0.2])
    guard.filter(ArmState(q, np.zeros(4), omx.GRIPPER_RANGE[1], 0.0),
                 Command(np.array([0.0, 0.05, 0.0, 0.0]), omx.GRIPPER_RANGE[1], CommandSource.OPERATOR, 0.05))
    guard.reset()
    problem = guard._constraints(q, q, 0.05)
    offsets, _ = guard._solve(problem, np.array([0.0, 0.3, 0.3, 0.3]))
    problem.satisfied(offsets, 1e-5)
    guard.increments(offsets)
    required_clearance(np.array([0.01]), 0.012, 0.2)


_warm_up_the_filter()


@pytest.fixture(scope="module")
def panel_warmed_up():
    """One panel screenshot: PySide6 makes its enums on first use, and an interrupt inside that leaves
    the attribute broken for every later example (seen: QPainter.RenderHint)."""
    import tempfile

    with tempfile.TemporaryDirectory() as folder, contextlib.redirect_stdout(io.StringIO()):
        main(["panel", "--screenshot", f"{folder}/panel.png", "--ticks", "2", "--run-dir", folder])
    from hmi.hand import Gesture
    from hmi.panel import draw_workspace
    from hmi.synthetic import POSES, landmarks

    draw_workspace(np.zeros((48, 64, 3), np.uint8), landmarks(POSES[Gesture.GRIP], (0.5, 0.5), 0.5, 64, 48))

RUN_SECONDS = 1.0
# an interrupt raised where Python swallows exceptions (a gc callback, a __del__) is lost and the
# command runs on: the alarm repeats until the example ends, slowly enough not to cut its clean-up short
REPEAT_SECONDS = 5.0
MALFORMED = ["nan", "inf", "-inf", "-1", "0", "1e309", "2.5", "", "abc", "99999", "-0.0", '"no"', "true",
             "/proc/x", "/nonexistent/file", ".", "1,2", "KEY", "KEY=", "=1", "reward=5", "max_episode_steps=2.5",
             "min_goal_change=10", "lever_source=vision2", "127.0.0.1:99999", "localhost:0", "models/policies/none"]
SAFE_VALUES = {  # flags whose values reach a device or the network: only harmless ones
    "--to": ["127.0.0.1", "127.0.0.1:99999", "localhost:0", "nowhere:abc"],
    "--port": ["/nonexistent/tty", "", "nan"],
    "--bind": ["127.0.0.1:0", "127.0.0.1:99999", "0.0.0.0:0", "abc"],
    "--lever-bind": ["127.0.0.1", "0.0.0.0", "abc"],
    "--camera": ["/nonexistent/folder", "99", "scripted"],
}
NEVER = {"--gui", "--help", "-h", "--resume", "--ray"}  # an interactive window, help text, a run to resume, a cluster


def leaves(top: argparse.ArgumentParser, prefix=()):
    """(subcommand words, its parser) for every runnable subcommand."""
    for action in top._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from leaves(sub, (*prefix, name))
            return
    yield prefix, top


STARTS_A_CLUSTER = {("bench", "ray")}  # a Ray cluster per example would be the fuzz's whole run
LEAVES = sorted((leaf for leaf in leaves(parser()) if leaf[0] not in STARTS_A_CLUSTER), key=lambda leaf: leaf[0])


class StillRunning(BaseException):
    """The command took its arguments and is running: stop it here."""


@st.composite
def command_lines(draw):
    words, sub = draw(st.sampled_from(LEAVES))
    argv = list(words)
    options = [a for a in sub._actions if a.option_strings and not NEVER & set(a.option_strings)]
    for action in draw(st.lists(st.sampled_from(options), max_size=4, unique_by=id)) if options else []:
        flag = action.option_strings[-1]
        argv.append(flag)
        if action.nargs != 0:
            argv.append(draw(st.sampled_from(SAFE_VALUES[flag]) if flag in SAFE_VALUES else
                             st.sampled_from(MALFORMED) | st.text(max_size=6)))
    for action in sub._actions:
        if not action.option_strings and not isinstance(action, argparse._SubParsersAction):
            argv.append(draw(st.sampled_from(["/nonexistent/run.mcap", ".", "nan"])))  # a positional
    if words == ("panel",):
        argv += ["--screenshot", "panel.png", "--ticks", "3"]  # never an open window
    if words in (("train",), ("bench", "agent")):
        argv += ["--num-envs", "1"]  # no worker processes for the interrupt to leave mid-step
    if words == ("bench", "robustness"):
        argv += ["--workers", "1"]
    if words == ("ros2", "bridge"):
        argv += ["--seconds", "0.5"]  # a bridge runs until told to stop
    if words == ("bench", "safety"):
        argv += ["--reference-samples", "0"]  # CasADi's callbacks would swallow the interrupt
    return argv


def interrupt(signum, frame):
    raise StillRunning()


def _caused_by(error: BaseException, kind: type) -> bool:
    while error is not None:
        if isinstance(error, kind):
            return True
        error = error.__cause__ or error.__context__
    return False


@pytest.fixture
def in_a_scratch_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # what a command writes by default lands here
    previous = signal.signal(signal.SIGALRM, interrupt)
    yield
    signal.setitimer(signal.ITIMER_REAL, 0.0)
    signal.signal(signal.SIGALRM, previous)


# random command lines when run by hand; in CI the same ones every run, so a red CI names a change
@settings(max_examples=80, deadline=None, phases=[Phase.explicit, Phase.generate],  # shrinking reruns slow commands
          derandomize=bool(os.environ.get("CI")), suppress_health_check=[HealthCheck.function_scoped_fixture])
@example(argv=["bench", "agent", "--config", "", "--num-envs", "1"])  # a folder as the recipe: once a traceback
@given(argv=command_lines())
def test_any_command_line_ends_in_a_code_and_at_most_one_line(panel_warmed_up, in_a_scratch_folder, argv):
    err, out = io.StringIO(), io.StringIO()
    code = None
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        signal.setitimer(signal.ITIMER_REAL, RUN_SECONDS, REPEAT_SECONDS)
        try:
            code = main(argv)
        except SystemExit as exit:
            code = exit.code
        except StillRunning:
            code = "running"  # it took these arguments and was running
        except SystemError as error:  # the interrupt landed inside numba loading a compiled function
            if not _caused_by(error, StillRunning):
                raise
            code = "running"
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
    if code == "running":
        return
    assert code in (0, 1, 2), (argv, code)
    assert err.getvalue().count("\n") <= 1, (argv, err.getvalue())
