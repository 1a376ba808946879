"""The per-operator calibration: a versioned JSON file, validated on load, written atomically.

Layout (version 1):
{
  "format": "whirl.calibration", "version": 1, "operator": "...", "created": "ISO-8601",
  "joints": {"gain_rad_per_deg": [16 floats], "offset_rad": [16 floats]},
  "palm": {"rotation": [[3x3]], "translation_m": [3], "scale": s},
  "report": {...}   # optional, the fit report that produced it
}
Joint k's affine map is q_k = gain_k * g_e(k) + offset_k, with e(k) the glove ergonomics index
that drives LEAP motor k (`convention.ERGO_INDEX_OF_JOINT`); the thumb's four maps serve the
direct baseline only (the hybrid retargeter solves the thumb by IK). The palm transform maps
glove-wrist points to LEAP palm points: x_L = scale * R @ x_G + t.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from retarget.atomic import atomic_write
from retarget.errors import CalibrationError, CalibrationFileError

FORMAT = "whirl.calibration"
VERSION = 1
NOMINAL_FILE = "nominal.json"


@dataclass(frozen=True)
class PalmTransform:
    """Similarity transform glove wrist frame -> LEAP palm frame."""

    rotation: NDArray[np.float64]  # (3, 3) R_GL
    translation_m: NDArray[np.float64]  # (3,) [m]
    scale: float

    def __post_init__(self) -> None:
        R, t = np.asarray(self.rotation, dtype=np.float64), np.asarray(self.translation_m, dtype=np.float64)
        if R.shape != (3, 3) or t.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(t).all()):
            raise CalibrationError(f"palm: rotation (3, 3) and translation_m (3,), finite; got {R.shape}, {t.shape}")
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise CalibrationError("palm.rotation must be a proper rotation (orthonormal, det +1)")
        if not (_finite_number(self.scale) and self.scale > 0):
            raise CalibrationError(f"palm.scale must be a positive finite number, got {self.scale!r}")

    def apply(self, x_glove: NDArray[np.float64]) -> NDArray[np.float64]:
        """Points `(..., 3)` glove frame -> LEAP palm frame."""
        return self.scale * (x_glove @ self.rotation.T) + self.translation_m

    def inverse_apply(self, x_leap: NDArray[np.float64]) -> NDArray[np.float64]:
        return ((x_leap - self.translation_m) @ self.rotation) / self.scale


@dataclass(frozen=True)
class Calibration:
    gain_rad_per_deg: NDArray[np.float64]  # (16,)
    offset_rad: NDArray[np.float64]  # (16,)
    palm: PalmTransform
    operator: str = "nominal"
    created: str = ""
    report: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("gain_rad_per_deg", "offset_rad"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != (16,) or not np.isfinite(a).all():
                raise CalibrationError(f"{name} must hold 16 finite numbers, got shape {a.shape}")

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "operator": self.operator,
            "created": self.created or datetime.now(UTC).isoformat(timespec="seconds"),
            "joints": {
                "gain_rad_per_deg": [float(x) for x in self.gain_rad_per_deg],
                "offset_rad": [float(x) for x in self.offset_rad],
            },
            "palm": {
                "rotation": [[float(x) for x in row] for row in self.palm.rotation],
                "translation_m": [float(x) for x in self.palm.translation_m],
                "scale": float(self.palm.scale),
            },
            "report": self.report,
        }

    def save(self, path: str | Path) -> Path:
        """Atomic write: a temporary file in the same folder, fsync, rename."""
        path = Path(path)
        data = (json.dumps(self.to_json(), indent=2) + "\n").encode()
        return atomic_write(path, lambda f: f.write(data))

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        path = Path(path)
        if not path.is_file():
            raise CalibrationFileError(f"calibration file {'is a folder' if path.is_dir() else 'not found'}: {path}")
        try:
            doc = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError) as exc:
            raise CalibrationFileError(f"{path}: unreadable ({exc})") from exc
        except json.JSONDecodeError as exc:
            raise CalibrationFileError(
                f"{path}: not valid JSON at line {exc.lineno} column {exc.colno} (truncated or edited?)"
            ) from exc
        return cls.from_json(doc, source=str(path))

    @classmethod
    def from_json(cls, doc: Any, source: str = "<calibration>") -> Calibration:
        """The calibration a parsed file holds; an invalid field -> `CalibrationFileError` naming `source` and it."""
        try:
            return cls._from_json(doc, source)
        except CalibrationFileError as exc:
            if exc.field is None:
                raise
            named = CalibrationFileError(f"{source}: {exc}")
            named.field = exc.field
            raise named from None

    @classmethod
    def _from_json(cls, doc: Any, source: str) -> Calibration:
        if not isinstance(doc, dict):
            raise CalibrationFileError(f"{source}: top level must be an object")
        if doc.get("format") != FORMAT:
            raise CalibrationFileError(f"must be {FORMAT!r}, got {doc.get('format')!r}", field="format")
        version = doc.get("version")
        if version != VERSION:
            raise CalibrationFileError(
                f"unsupported version {version!r}; this whirl reads version {VERSION}", field="version"
            )
        operator = doc.get("operator", "")
        if not isinstance(operator, str):
            raise CalibrationFileError("must be a string", field="operator")
        gain = _vector(doc, ("joints", "gain_rad_per_deg"), 16)
        offset = _vector(doc, ("joints", "offset_rad"), 16)
        R = _matrix(doc, ("palm", "rotation"))
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise CalibrationFileError("must be a proper rotation (orthonormal, det +1)", field="palm.rotation")
        t = _vector(doc, ("palm", "translation_m"), 3)
        scale = _get(doc, ("palm", "scale"))
        if not _finite_number(scale) or scale <= 0:
            raise CalibrationFileError(f"must be a positive finite number, got {scale!r}", field="palm.scale")
        report = doc.get("report", {})
        if not isinstance(report, dict):
            raise CalibrationFileError("must be an object", field="report")
        created = doc.get("created", "")
        return cls(gain, offset, PalmTransform(R, t, float(scale)), operator, str(created), report)

    @classmethod
    def nominal(cls) -> Calibration:
        """The default calibration shipped with whirl (fit to the synthetic glove's default hand)."""
        path = Path(str(resources.files("calibration") / "data" / NOMINAL_FILE))
        return cls.load(path)


def _finite_number(x: Any) -> bool:
    """A JSON number that is a finite float (a 400-digit integer is not: float() overflows)."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return False
    try:
        return math.isfinite(float(x))
    except OverflowError:
        return False


def _get(doc: dict[str, Any], keys: tuple[str, ...]) -> Any:
    node: Any = doc
    for i, k in enumerate(keys):
        if not isinstance(node, dict) or k not in node:
            raise CalibrationFileError("missing", field=".".join(keys[: i + 1]))
        node = node[k]
    return node


def _vector(doc: dict[str, Any], keys: tuple[str, ...], n: int) -> NDArray[np.float64]:
    value = _get(doc, keys)
    name = ".".join(keys)
    if not isinstance(value, list) or len(value) != n:
        got = f"{len(value)} entries" if isinstance(value, list) else type(value).__name__
        raise CalibrationFileError(f"must be a list of {n} numbers, got {got}", field=name)
    if not all(_finite_number(x) for x in value):
        raise CalibrationFileError(f"must hold {n} finite numbers", field=name)
    return np.array(value, dtype=np.float64)


def _matrix(doc: dict[str, Any], keys: tuple[str, ...]) -> NDArray[np.float64]:
    value = _get(doc, keys)
    name = ".".join(keys)
    if not (isinstance(value, list) and len(value) == 3 and all(isinstance(r, list) and len(r) == 3 for r in value)):
        raise CalibrationFileError("must be a 3x3 list of lists", field=name)
    flat = [x for r in value for x in r]
    if not all(_finite_number(x) for x in flat):
        raise CalibrationFileError("must hold 9 finite numbers", field=name)
    return np.array(value, dtype=np.float64)
