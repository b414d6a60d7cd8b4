"""Files written whole or not at all."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from models.errors import InvalidValue


def write_together(writers: dict[Path, Callable[[Path], None]], what: str, then: str = "run again") -> None:
    """Each file written by its writer to a temporary file beside it, then all put in place at once:
    a write the system refuses (a full disk) leaves every file as it was, and is one error naming
    `what` and saying to free space and `then`."""
    partial = {path: path.with_name(f".{path.stem}.partial{path.suffix}") for path in writers}
    try:
        for path, write in writers.items():
            path.parent.mkdir(parents=True, exist_ok=True)
            write(partial[path])
    except BaseException as error:  # a full disk, or Ctrl-C: no partial file is left behind
        for path in partial.values():
            path.unlink(missing_ok=True)
        if not isinstance(error, OSError):
            raise
        raise InvalidValue(f"cannot write {what} ({error.strerror}); the files as they were are kept: free some "
                           f"space, then {then}") from None
    for path, written in partial.items():
        written.replace(path)
