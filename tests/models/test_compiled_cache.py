"""A damaged numba cache is compiled again, not a failure on every run (models.compiled_cache)."""

import subprocess
import sys
from pathlib import Path

import pytest

MODULE = """
import numba
compiled = numba.njit(cache=True)

@compiled
def twice(x):
    return 2 * x
"""
RUN = """
import sys
sys.path.insert(0, sys.argv[1])
import cached
if sys.argv[2] == "check":
    from models.compiled_cache import drop_unreadable
    print(len(drop_unreadable(vars(cached))))
print(cached.twice(21))
"""


def run(folder: Path, check: bool) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", RUN, str(folder), "check" if check else "plain"],
                          capture_output=True, text=True, timeout=300, cwd=Path(__file__).resolve().parents[2])


def damage_index(path: Path) -> None:
    path.write_bytes(b"\xe4" + path.read_bytes()[1:])


def cut_short(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:100])


@pytest.mark.parametrize("damage, suffix", [(damage_index, "nbi"), (cut_short, "nbi"), (cut_short, "nbc")])
def test_a_damaged_cache_file_is_dropped_and_the_function_compiled_again(tmp_path, damage, suffix):
    (tmp_path / "cached.py").write_text(MODULE)
    assert run(tmp_path, check=True).stdout.split() == ["0", "42"]  # compiled and cached; nothing dropped
    cache = tmp_path / "__pycache__"
    files = sorted(cache.glob(f"*.{suffix}"))
    assert len(files) == 1
    damage(files[0])
    assert run(tmp_path, check=False).returncode != 0  # numba alone fails on it, every run
    assert run(tmp_path, check=True).stdout.split() == ["2", "42"]  # index and data dropped, compiled again
    assert run(tmp_path, check=True).stdout.split() == ["0", "42"]  # and cached anew
