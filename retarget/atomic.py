"""Atomic file writes: a temporary file in the target's folder, fsync, then rename."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

from retarget.errors import OutputPathError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_output_file(path: Path) -> Path:
    """Make `path`'s folder; raise `OutputPathError` where `path` is a folder or a folder on its way a file."""
    if path.is_dir():
        raise OutputPathError(f"{path} is a folder: give a file path to write")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as exc:
        raise OutputPathError(f"cannot write {path}: a part of {path.parent} is a file, not a folder") from exc
    except OSError as exc:
        raise OutputPathError(f"cannot make the folder of {path}: {exc.strerror}") from exc
    try:  # (a file made and removed: permissions alone do not tell, e.g. root in /proc)
        with tempfile.TemporaryFile(dir=path.parent):
            pass
    except OSError as exc:
        raise OutputPathError(f"cannot write {path}: {path.parent} takes no new file ({exc.strerror})") from None
    return path


def atomic_write(path: Path, write: Callable[[IO[bytes]], object]) -> Path:
    """Call `write(f)` on a temporary binary file, then replace `path` with it; no partial file is
    ever left at `path`, and the temporary file is removed on failure."""
    check_output_file(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.chmod(f.fileno(), 0o666 & ~_umask())  # (mkstemp makes it 0600: the mode a plain open would give)
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
