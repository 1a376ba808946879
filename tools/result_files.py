"""Reading the JSON records a ladder and its controls leave in their folder (cells, controls, run records).

They are written atomically, so a damaged one was damaged after the fact (a copy cut short, an edit). A command
that would silently treat it as absent (a report section gone, a record lost) names it instead: `read_record`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from retarget.errors import ConfigError

CELL_KEYS = ("method", "seed", "eval", "eval_episodes")  # (what every cell `whirl experiment ladder` writes holds)


def read_record(path: Path, redo: str, kind: type = dict) -> Any | None:
    """The JSON at `path` (None where there is no file); unreadable or not a JSON `kind` -> ConfigError naming it and
    `redo`, what to do about it (e.g. "delete it to run the placebo afresh, or restore it")."""
    if not path.is_file():
        return None
    try:
        obj = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path} is unreadable ({type(exc).__name__}): {redo}") from None
    if not isinstance(obj, kind):
        raise ConfigError(f"{path} holds a JSON {type(obj).__name__}, not the {kind.__name__} it should: {redo}")
    return obj


def malformed(path: Path, exc: BaseException, redo: str) -> ConfigError:
    """The error for a record whose entries are not what its writer writes (a KeyError, TypeError ...)."""
    return ConfigError(f"{path} is not as its command writes it ({type(exc).__name__}: {exc}): {redo}")
