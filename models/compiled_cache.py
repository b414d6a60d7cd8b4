"""numba's on-disk cache of compiled functions, checked before numba reads it.

numba 0.68 raises on a cache file that was cut short or overwritten (a write interrupted, a disk
that filled) instead of compiling again (numba issue 10434), so one bad file failed every later
run. A module of cached functions calls `drop_unreadable(globals())` once they are defined: a
function whose index or data files do not read loses them, and numba compiles it again and writes
them anew. The check reads each index (a few ms in all) and walks each data file's pickle opcodes
without running them (about 25 ms for all of Mimir's).
"""

from __future__ import annotations

import pickle
import pickletools
from pathlib import Path


def drop_unreadable(namespace: dict) -> list[Path]:
    """Remove the cache files of every cached numba function in `namespace` (a module's globals)
    whose files do not read; the files removed."""
    dropped = []
    for value in list(namespace.values()):
        files = getattr(getattr(value, "_cache", None), "_cache_file", None)
        if files is None or not hasattr(files, "_index_path"):
            continue  # not a numba function cached on disk
        index = Path(files._index_path)
        if not _reads(index, files._version):
            stem = index.name[:-len(".nbi")]
            for path in [index, *index.parent.glob(f"{stem}.*.nbc")]:
                path.unlink(missing_ok=True)
                dropped.append(path)
    return dropped


def _reads(index: Path, version: str) -> bool:
    """The index and every data file it names read as numba wrote them (a missing index reads: numba
    compiles; one another numba wrote too: numba ignores it)."""
    try:
        with open(index, "rb") as file:
            if pickle.load(file) != version:
                return True
            _, overloads = pickle.loads(file.read())
        for name in overloads.values():
            data = index.parent / name
            if data.exists():
                for _ in pickletools.genops(data.read_bytes()):
                    pass
    except FileNotFoundError:
        return True
    except Exception:  # a damaged pickle raises any of a dozen kinds; each means the same: compile again
        return False
    return True
