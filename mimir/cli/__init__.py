"""The `mimir` command, its subcommands by group:

  mimir demo / panel / report     sessions on the simulated or real rig, and their run logs (run.py)
  mimir bench ...                 the benchmarks: sim, expert, safety, agent, vision, hmi, handover, rig
  mimir train / eval / average    DDPG + HER on a goal environment, saved policies (learn.py)
  mimir rig check, lever-sensor   the real hardware (hardware.py)
  mimir vision calibrate          the end-effector camera (vision.py)

A problem the user can fix (models.errors.UserError) ends as one line on stderr and exit code 2;
anything else is a bug and shows its traceback.
"""

from __future__ import annotations

import argparse
import errno
import os
import sys

# Before numpy loads: every matrix here is small (the safety filter's QP rows are 310 x 40), and
# OpenBLAS's threads cost more than they give; with two threads on two busy cores the filter's
# p50 was 2.4 ms, with one 0.86 ms.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from mimir.cli import bench, hardware, learn, run, vision  # noqa: E402
from mimir.cli.common import check_outputs  # noqa: E402
from models.errors import UserError  # noqa: E402

INTERRUPTED = 130  # the shell's exit code for a command ended by SIGINT
DISK_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)  # a write the system refused for want of room


def _one_line(message: str) -> str:
    """A message with whatever line breaks a user's text brought into it shown, not broken on."""
    return message.replace("\r", "\\r").replace("\n", "\\n")


class OneLineParser(argparse.ArgumentParser):
    """Argument errors as one line, like every other error a user can fix (subcommands' parsers are
    of the same class)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {_one_line(message)} (see {self.prog} --help)\n")


def parser() -> argparse.ArgumentParser:
    top = OneLineParser(prog="mimir", description="Human-machine cooperation on an OpenManipulator-X.")
    commands = top.add_subparsers(dest="command", required=True)
    for group in (run, bench, learn, hardware, vision):
        group.add_commands(commands)
    return top


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering unless the user chose otherwise
    args = parser().parse_args(argv)
    try:
        check_outputs(args)
        return args.run(args)
    except UserError as error:
        print(f"mimir: {_one_line(str(error))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C: the command's own ways out have held the arm and closed its log
        print(f"mimir: {args.command} interrupted", file=sys.stderr)
        return INTERRUPTED
    except OSError as error:  # a file the command writes last (a plot, a report) when the disk is full
        if error.errno not in DISK_FULL:
            raise
        print(f"mimir: {args.command} could not write {error.filename or 'its output'} ({error.strerror}); what "
              f"it wrote before is kept: free some space", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
