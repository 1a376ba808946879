"""Stored bench baselines: `whirl bench X --save [PATH]` keeps a run's JSON result, `--compare [PATH]` reads one back.

The default path is `.whirl-bench/X.json`. A baseline is read, and checked to be a result of the same bench, before
the bench runs, so a wrong path or a foreign file costs no minutes of measuring; so is a baseline measured with
other settings (another --duration, other cameras, ...): a comparison of unlike runs is refused, naming the settings
that differ. A result keeps the settings it was measured with under `settings` (flag name -> value; a baseline from
before they were recorded: what its figures tell of them). Comparisons print current / baseline for each bench's
headline figures, and say so when the two ran on different CPUs: timings from another machine are not a regression.
A result names the commit it was measured on (`commit`, "-dirty" with uncommitted changes), the host and the time
(`created`, UTC); a comparison names the baseline's where they are another machine's or commit's.
"""

from __future__ import annotations

import json
import platform
import subprocess
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from retarget.errors import WhirlError

DIR = Path(".whirl-bench")
REPO = Path(__file__).resolve().parents[1]


def baseline_path(arg: str, bench: str) -> Path:
    """`arg` as given to --save / --compare ("" when the flag has no value: the default path)."""
    return Path(arg) if arg else DIR / f"{bench}.json"


def read_baseline(
    arg: str | None,
    bench: str,
    keys: Mapping[str, type] | Iterable[str],
    settings: Mapping[str, Any] | None = None,
    legacy: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
) -> dict[str, Any] | None:
    """The stored result to compare with (None without --compare); a missing, unreadable or foreign file, or one
    measured with other `settings` than this run's, or whose `keys` are damaged -> `WhirlError` naming it. `keys`:
    top-level entries every result of this bench has (a mapping: and the JSON type of each, dict or list); `legacy`:
    the settings a result from before they were recorded tells of (its figures)."""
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
    kinds = dict(keys) if isinstance(keys, Mapping) else {}
    if "settings" in raw:  # (absent: a result from before they were recorded)
        kinds["settings"] = dict
    damaged = [f"{k!r} is {type(raw[k]).__name__}, not {t.__name__}" for k, t in kinds.items() if type(raw[k]) is not t]
    if damaged:
        raise WhirlError(f"{path} is a damaged `whirl bench {bench}` result ({'; '.join(damaged)}); {again}")
    if settings is not None:
        held = baseline_settings(raw, legacy)
        diff = [k for k in settings if k in held and held[k] != settings[k]]
        if diff:
            raise WhirlError(
                f"{path} was measured with {flags(held, diff)}, this run with {flags(settings, diff)}: figures of "
                f"unlike runs do not compare; run with {flags(held, diff)}, or --save a new baseline to another file"
            )
    return raw


def baseline_settings(
    raw: dict[str, Any], legacy: Callable[[dict[str, Any]], dict[str, Any]] | None = None
) -> dict[str, Any]:
    """The settings a stored result was measured with: its `settings`, or what `legacy` reads of them from its
    figures ({} where neither tells)."""
    held = raw.get("settings")
    if isinstance(held, dict):
        return held
    try:
        return legacy(raw) if legacy is not None else {}
    except (KeyError, TypeError, ValueError, AttributeError):  # (a damaged result tells nothing of them)
        return {}


def flag(name: str, value: Any) -> str:
    """A setting as the command line gives it: `--duration 60`, `--no-pin`, `no --cameras`."""
    opt = "--" + name.replace("_", "-")
    if value is True:
        return opt
    if value is None or value is False or value == []:
        return f"no {opt}"
    if isinstance(value, list):
        return f"{opt} {','.join(map(str, value))}"
    if isinstance(value, float):
        return f"{opt} {value:g}"
    return f"{opt} {value}"


def flags(settings: Mapping[str, Any], names: Iterable[str]) -> str:
    return " ".join(flag(k, settings.get(k)) for k in names)


def unrecorded_note(current: dict[str, Any], baseline: dict[str, Any], legacy: Callable[..., Any] | None) -> str:
    """A line naming the settings of this run the baseline does not record ("" when it records them all)."""
    held = baseline_settings(baseline, legacy)
    unknown = [k for k in current.get("settings", {}) if k not in held]
    if not unknown:
        return ""
    return f"note: the baseline does not record {', '.join('--' + k.replace('_', '-') for k in unknown)}\n"


def stamp(result: dict[str, Any]) -> dict[str, Any]:
    """The result with the CPU's model name (`cpu`) if it has none, for `machine_note`, and the commit, host and
    time it was measured on, for `provenance_note`."""
    from learning.precision import cpu_model

    result.setdefault("cpu", cpu_model())
    result.setdefault("commit", commit())
    result.setdefault("host", platform.node() or None)
    result.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    return result


def commit() -> str | None:
    """The checkout's commit ("-dirty" with uncommitted changes to tracked files); None outside a git checkout (an
    installed copy: a repository around it, e.g. of its virtual environment's folder, is not its commit)."""
    if not (REPO / ".git").exists():
        return None
    try:
        head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                              text=True, timeout=10)  # fmt: skip
        if head.returncode != 0:
            return None
        status = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("-dirty" if status.returncode == 0 and status.stdout.strip() else "")


def provenance_note(current: dict[str, Any], baseline: dict[str, Any]) -> str:
    """A line naming the baseline's host, commit and time where its host or commit is not this run's ("" when
    both are the same); "unknown" for what a baseline from before they were recorded does not say."""
    keys = ("host", "commit")
    if all(baseline.get(k) == current.get(k) for k in keys):
        return ""
    said = ", ".join(f"{k} {baseline.get(k) or 'unknown'}" for k in keys)
    now = ", ".join(f"{k} {current.get(k) or 'unknown'}" for k in keys)
    return (
        f"note: the baseline is of {said} (saved {baseline.get('created') or 'at an unknown time'}); this run: {now}\n"
    )


def write_json(result: dict[str, Any], path: str | Path) -> Path:
    """A bench result as JSON at `path` (its folder made as needed) -> the path."""
    from retarget.atomic import atomic_write

    data = (json.dumps(result, indent=2) + "\n").encode()
    return atomic_write(Path(path), lambda f: f.write(data))


def save_baseline(result: dict[str, Any], arg: str, bench: str) -> Path:
    return write_json(result, baseline_path(arg, bench))


def table(result: dict[str, Any], key: str) -> dict[str, Any]:
    """`result[key]` where it is a table of figures ({} where it is none: a baseline's missing or damaged part)."""
    part = result.get(key)
    return part if isinstance(part, dict) else {}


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
