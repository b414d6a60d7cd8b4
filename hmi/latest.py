"""A camera and its hand tracking off the control tick: a thread reads and tracks frame after frame,
and the tick takes the latest result at once, whatever the tracker is doing. A frame carries its
capture time, so a result the thread has not renewed in time reads as stale to the loop (its gesture
times out to STOP, hmi.fsm), never as a late tick."""

from __future__ import annotations

import threading
from typing import Callable

from models.errors import DeviceFault


class LatestFrame:
    """`read()` (slow: a camera frame and MediaPipe) run over and over in a thread of its own;
    calling the object gives the newest result. The first call waits for the first result; a failure
    of `read` (a camera that died, StopIteration at the end of a recording) is raised by the next call."""

    def __init__(self, read: Callable[[], tuple], first_timeout: float = 10.0):
        self._read, self._first_timeout = read, first_timeout
        self._latest: tuple | None = None
        self._failure: BaseException | None = None
        self._fresh = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="camera", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                result = self._read()
            except BaseException as failure:  # handed to the tick, which decides what it means
                with self._fresh:
                    self._failure = failure
                    self._fresh.notify_all()
                return
            with self._fresh:
                self._latest = result
                self._fresh.notify_all()

    def __call__(self) -> tuple:
        with self._fresh:
            if self._latest is None and self._failure is None:
                self._fresh.wait(self._first_timeout)
            if self._failure is not None:
                raise self._failure
            if self._latest is None:
                raise DeviceFault(f"the camera gave no frame within {self._first_timeout:g} s; check that it is "
                                  f"connected and not used by another program")
            return self._latest

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
