"""Stored bench baselines: `whirl bench X --save [PATH]` keeps a run's JSON result, `--compare [PATH]` reads one back.

The default path is `.whirl-bench/X.json`. A baseline is read, and checked to be a result of the same bench, before
the bench runs, so a wrong path or a foreign file costs no minutes of measuring. Comparisons print current /
baseline for each bench's headline figures, and say so when the two ran on different CPUs: timings from another
machine are not a regression.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from retarget.errors import WhirlError

DIR = Path(".whirl-bench")


def baseline_path(arg: str, bench: str) -> Path:
    """`arg` as given to --save / --compare ("" when the flag has no value: the default path)."""
    return Path(arg) if arg else DIR / f"{bench}.json"


def read_baseline(arg: str | None, bench: str, keys: Iterable[str]) -> dict[str, Any] | None:
    """The stored result to compare with (None without --compare); a missing, unreadable or foreign file ->
    `WhirlError` naming it. `keys`: top-level entries every result of this bench has."""
    if arg is None:
        return None
    path = baseline_path(arg, bench)
    if not path.is_file():
        what = "a folder" if path.is_dir() else "no baseline"
        raise WhirlError(
            f"{what} to compare with at {path}; run `whirl bench {bench} --save{' ' + arg if arg else ''}` first"
        )
    again = f"give a file that `whirl bench {bench} --save` wrote"  # (not --save there: it would overwrite this one)
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise WhirlError(f"{path} is not a readable JSON baseline ({type(e).__name__}: {e}); {again}") from None
    missing = [k for k in keys if not isinstance(raw, dict) or k not in raw]
    if missing:
        raise WhirlError(f"{path} is not a `whirl bench {bench}` result (no {', '.join(map(repr, missing))}); {again}")
    return raw


def stamp(result: dict[str, Any]) -> dict[str, Any]:
    """The result with the CPU's model name (`cpu`) if it has none, for `machine_note`."""
    from learning.precision import cpu_model

    result.setdefault("cpu", cpu_model())
    return result


def write_json(result: dict[str, Any], path: str | Path) -> Path:
    """A bench result as JSON at `path` (its folder made as needed) -> the path."""
    from retarget.atomic import atomic_write

    data = (json.dumps(result, indent=2) + "\n").encode()
    return atomic_write(Path(path), lambda f: f.write(data))


def save_baseline(result: dict[str, Any], arg: str, bench: str) -> Path:
    return write_json(result, baseline_path(arg, bench))


def ratios(current: dict[str, Any], baseline: dict[str, Any], keys: Iterable[str]) -> str:
    """ "k current/baseline" for each of `keys` that both hold as numbers."""
    parts = []
    for k in keys:
        a, b = current.get(k), baseline.get(k)
        if isinstance(a, int | float) and isinstance(b, int | float):
            parts.append(f"{k} {a:.3g}/{b:.3g}")
    return ", ".join(parts)


def machine_note(current: dict[str, Any], baseline: dict[str, Any], key: str = "cpu") -> str:
    """A warning line when the two results name different CPUs ("" when the same or unknown)."""
    a, b = current.get(key), baseline.get(key)
    if a is None or b is None or a == b:
        return ""
    return f"note: the baseline ran on {b!r}, this run on {a!r}; their timings do not compare\n"
