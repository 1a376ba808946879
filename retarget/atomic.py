"""Atomic file writes: a temporary file in the target's folder, fsync, then rename."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

from retarget.errors import OutputPathError


def check_output_file(path: Path) -> Path:
    """Make `path`'s folder; raise `OutputPathError` where `path` is a folder or a folder on its way a file."""
    if path.is_dir():
        raise OutputPathError(f"{path} is a folder: give a file path to write")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as exc:
        raise OutputPathError(f"cannot write {path}: a part of {path.parent} is a file, not a folder") from exc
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
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
