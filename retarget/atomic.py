"""Atomic file writes: a temporary file in the target's folder, fsync, then rename."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

from retarget.errors import OutputPathError


def _umask() -> int:
    """The process's umask. Read from /proc on Linux: `os.umask` can only read it by setting it for a moment, and
    a file another thread made in that moment (the recorder's, a checkpoint's) would get mode 0666."""
    try:
        with open("/proc/self/status", "rb") as f:
            for line in f:
                if line.startswith(b"Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _make_folder(path: Path) -> None:
    if path.is_dir():
        raise OutputPathError(f"{path} is a folder: give a file path to write")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as exc:
        raise OutputPathError(f"cannot write {path}: a part of {path.parent} is a file, not a folder") from exc
    except OSError as exc:
        raise OutputPathError(f"cannot make the folder of {path}: {exc.strerror}") from exc


def _no_new_file(path: Path, exc: OSError) -> OutputPathError:
    return OutputPathError(f"cannot write {path}: {path.parent} takes no new file ({exc.strerror})")


def check_output_file(path: Path) -> Path:
    """Make `path`'s folder; raise `OutputPathError` where `path` is a folder, a folder on its way a file, or its
    folder takes no new file (a file is made there and removed: permissions alone do not tell, e.g. root in /proc)."""
    _make_folder(path)
    try:
        with tempfile.TemporaryFile(dir=path.parent):
            pass
    except OSError as exc:
        raise _no_new_file(path, exc) from None
    return path


def atomic_write(path: Path, write: Callable[[IO[bytes]], object]) -> Path:
    """Call `write(f)` on a temporary binary file, then replace `path` with it; no partial file is
    ever left at `path`, and the temporary file is removed on failure. A path that cannot be written: as
    `check_output_file`, the temporary file being its probe."""
    _make_folder(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise _no_new_file(path, exc) from None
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
