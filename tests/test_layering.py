"""The one-way structure of shared/DESIGN.md, held: import-linter's contracts (pyproject.toml), and
what importing the real-rig side loads."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("models", "sim", "agent", "safety", "vision", "rig", "hmi", "mimir")


def loaded_after(statement: str, *names: str) -> list[str]:
    """Which of the top-level module `names` a fresh interpreter has loaded after `statement`."""
    probe = f"import sys\n{statement}\nprint(' '.join(n for n in {names!r} if n in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True)
    return out.stdout.split()


def test_the_import_contracts_hold():
    result = subprocess.run([str(Path(sys.executable).parent / "lint-imports"), "--no-logo", "--no-cache"],
                            cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def test_a_broken_contract_is_seen(tmp_path):
    """The check can fail: in a copy of the tree where a module of sim imports safety inside a
    function, the independence contract breaks."""
    for package in PACKAGES:
        shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__", "*.pt"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    (tmp_path / "sim" / "intruder.py").write_text("def late():\n    import safety.filter\n")
    result = subprocess.run([str(Path(sys.executable).parent / "lint-imports"), "--no-logo", "--no-cache"],
                            cwd=tmp_path, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(tmp_path)})
    assert result.returncode != 0 and "sim.intruder -> safety.filter" in result.stdout


@pytest.mark.parametrize("statement", ["import hmi.loop", "import hmi.ai", "import hmi.runlog"])
def test_the_real_rig_loop_needs_no_simulator(statement):
    assert loaded_after(statement, "mujoco", "gymnasium", "sim") == []


def test_the_dynamixel_driver_loads_no_emulator():
    assert loaded_after("import rig.dynamixel", "rig.emulator") == []
    assert loaded_after("import rig.emulator", "rig.emulator") == ["rig.emulator"]  # the probe does see it


def test_ruff_is_clean():
    result = subprocess.run([str(Path(sys.executable).parent / "ruff"), "check", "."], cwd=ROOT,
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
