"""The lever sensor's side runs on a bare Raspberry Pi: the standard library, numpy and spidev only."""

import signal
import subprocess
import sys
import time
from pathlib import Path

from models.lever import Calibration
from rig.lever_link import LeverReceiver, write_key

RAW = 700  # the fake ADC's count

FAKE_SPIDEV = f'''
class SpiDev:
    """An MCP3001 whose input reads {RAW}, behind spidev's interface."""
    mode = max_speed_hz = 0

    def open(self, bus, device):
        pass

    def xfer2(self, data):
        raw = {RAW}
        return [0xC0 | raw >> 5, (raw & 0x1F) << 3 | (raw >> 1 & 1) << 2 | (raw >> 2 & 1) << 1 | (raw >> 3 & 1)]

    def close(self):
        pass
'''

WITHOUT_THE_HEAVY_ONES = '''
import importlib.abc, runpy, sys

class Unimportable(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {"pydrake", "torch", "mujoco", "mediapipe", "gymnasium", "numba", "cv2", "mcap"}:
            raise ImportError(f"{name} is not on this Raspberry Pi")

sys.meta_path.insert(0, Unimportable())
sys.path.insert(0, sys.argv.pop(1))  # the fake spidev
sys.argv[0] = "lever_sender"
runpy.run_module("rig.lever_sender", run_name="__main__")
'''


def test_the_sender_runs_without_drake_torch_mujoco_or_mediapipe_and_the_host_takes_its_readings(tmp_path):
    (tmp_path / "spidev.py").write_text(FAKE_SPIDEV)
    key = write_key(tmp_path / "lever.key")
    receiver = LeverReceiver(("127.0.0.1", 0), key=key)
    sender = subprocess.Popen(
        [sys.executable, "-c", WITHOUT_THE_HEAVY_ONES, str(tmp_path), "--to", f"127.0.0.1:{receiver.address[1]}",
         "--key", str(key), "--rate", "50"], cwd=Path(__file__).resolve().parents[2], stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        reading, deadline = None, time.monotonic() + 30
        while reading is None and time.monotonic() < deadline and sender.poll() is None:
            time.sleep(0.1)
            reading = receiver.latest()
    finally:
        sender.send_signal(signal.SIGINT)
        out, err = sender.communicate(timeout=30)
        receiver.close()
    assert reading is not None, err
    assert abs(reading.angle - Calibration().to_angle(RAW)) < 1e-9
    assert sender.returncode == 0 and "sending the lever angle" in out


def test_the_sender_refuses_a_bad_address_in_one_line_before_the_spi_device_opens(capsys):
    from rig.lever_sender import main

    assert main(["--to", "127.0.0.1:70000"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not a UDP port" in err
