"""Crash-safe files for the learner: every save is atomic, every load is typed.

A save writes a temporary file beside the target, flushes it to disk and renames it over the target
(``os.replace`` is atomic on POSIX and Windows), so a crash at any instant leaves either the old file or
the new one, never a truncated one. A load that meets a missing, truncated or foreign file raises
`CheckpointError` naming the file and what to do, instead of torch's or numpy's internal error. Every
torch load uses ``weights_only=True``: a checkpoint can hold tensors, containers and numbers, never code.
"""

from __future__ import annotations

import json
import pickle
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from retarget.atomic import atomic_write
from retarget.errors import CheckpointError

#: What torch / numpy raise on a file that is truncated or not theirs. OSError too: torch 2.13 reads a zip cut
#: short as "[Errno 22] Invalid argument" (a missing file is told apart before the load).
_READ_ERRORS = (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError, KeyError, OSError)


def write_atomic(path: str | Path, write: Callable[[IO[bytes]], object]) -> None:
    """Call `write` on a binary file that becomes `path` only once it is complete and on disk
    (`retarget.atomic.atomic_write`)."""
    atomic_write(Path(path), write)


def write_text_atomic(path: str | Path, text: str) -> None:
    write_atomic(path, lambda f: f.write(text.encode()))


def save_torch(obj: Any, path: str | Path) -> None:
    """``torch.save`` to `path`, atomically."""
    import torch

    write_atomic(path, lambda f: torch.save(obj, f))


def load_torch(path: str | Path, what: str = "checkpoint") -> Any:
    """``torch.load(path, weights_only=True)``; a missing, truncated or foreign file -> `CheckpointError`."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no {what} file here", str(path))
    try:
        return torch.load(path, weights_only=True)
    except _READ_ERRORS as e:
        raise CheckpointError(
            f"unreadable {what} ({path.stat().st_size} bytes: truncated, or not a torch file of plain tensors): "
            f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}",
            str(path),
        ) from e


def trim_metrics(path: Path, step: int) -> None:
    """Keep the metric lines a run resumed at `step` has behind it: complete lines of steps <= `step`. A crash
    can leave a half-written last line, and lines past the last checkpoint whose updates the resume repeats."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and isinstance(row.get("step"), int) and row["step"] <= step:
            kept.append(line + "\n")
    write_text_atomic(path, "".join(kept))


__all__ = ["load_torch", "save_torch", "trim_metrics", "write_atomic", "write_text_atomic"]
