"""The glove sample value type and the `.npz` glove trajectory file.

File layout (`.npz`): `t` (T,) [s] strictly increasing, `ergonomics` (T, 20) [deg],
`tips` (T, 5, 3) [m]. Ergonomics are the Manus ergonomics angles of one hand: thumb, index,
middle, ring, pinky, each [MCPSpread, MCPStretch, PIPStretch, DIPStretch] (thumb: CMC spread,
CMC flex, MCP flex, IP flex). Tips are the five fingertip positions in the same finger order,
in a right-handed frame fixed to the glove's wrist: x distal, y radial (toward the thumb),
z dorsal (out of the back of the hand).
"""

from __future__ import annotations

import math
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from retarget.atomic import atomic_write
from retarget.convention import N_ERGONOMICS, N_GLOVE_FINGERS
from retarget.errors import GloveFileError, InvalidInputError

TIPS_SHAPE = (N_GLOVE_FINGERS, 3)


def _as_array(name: str, value: ArrayLike, shape: tuple[int, ...]) -> NDArray[np.float64]:
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be numeric with shape {shape}: {exc}") from exc
    if a.shape != shape:
        raise InvalidInputError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))[0].tolist()
        raise InvalidInputError(f"{name} must be finite; non-finite value at index {bad}")
    a.flags.writeable = False
    return a


@dataclass(frozen=True, slots=True)
class GloveSample:
    """One glove reading. Construction validates; the arrays are read-only."""

    t: float  # [s]
    ergonomics: NDArray[np.float64]  # (20,) [deg]
    tips: NDArray[np.float64]  # (5, 3) [m], glove wrist frame

    def __post_init__(self) -> None:
        try:
            t = float(self.t)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"t must be a number of seconds, got {self.t!r}") from exc
        if not math.isfinite(t):
            raise InvalidInputError(f"t must be finite, got {t}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "ergonomics", _as_array("ergonomics", self.ergonomics, (N_ERGONOMICS,)))
        object.__setattr__(self, "tips", _as_array("tips", self.tips, TIPS_SHAPE))

    @classmethod
    def trusted(cls, t: float, ergonomics: NDArray[np.float64], tips: NDArray[np.float64]) -> GloveSample:
        """Build without validation, for producers that validated whole arrays already
        (a loaded trajectory). Consumers still treat such samples as untrusted."""
        s = object.__new__(cls)
        object.__setattr__(s, "t", t)
        object.__setattr__(s, "ergonomics", ergonomics)
        object.__setattr__(s, "tips", tips)
        return s


@dataclass(frozen=True)
class GloveTrajectory:
    """A recorded or synthetic glove stream; see the module docstring for the file layout."""

    t: NDArray[np.float64]  # (T,) [s]
    ergonomics: NDArray[np.float64]  # (T, 20) [deg]
    tips: NDArray[np.float64]  # (T, 5, 3) [m]

    def __post_init__(self) -> None:
        for name in ("t", "ergonomics", "tips"):
            kind = np.asarray(getattr(self, name)).dtype.kind
            if kind not in "iuf":
                raise InvalidInputError(f"{name} must hold real numbers, got dtype kind {kind!r}")
        t = np.asarray(self.t, dtype=np.float64)
        if t.ndim != 1 or t.shape[0] < 1:
            raise InvalidInputError(f"t must have shape (T,) with T >= 1, got {t.shape}")
        n = t.shape[0]
        ergo = np.asarray(self.ergonomics, dtype=np.float64)
        tips = np.asarray(self.tips, dtype=np.float64)
        if ergo.shape != (n, N_ERGONOMICS):
            raise InvalidInputError(f"ergonomics must have shape ({n}, {N_ERGONOMICS}), got {ergo.shape}")
        if tips.shape != (n, *TIPS_SHAPE):
            raise InvalidInputError(f"tips must have shape ({n}, 5, 3), got {tips.shape}")
        for name, a in (("t", t), ("ergonomics", ergo), ("tips", tips)):
            if not np.isfinite(a).all():
                first = int(np.flatnonzero(~np.isfinite(a.reshape(n, -1)).all(axis=1))[0])
                raise InvalidInputError(f"{name} has a non-finite value at frame {first}")
        if n > 1 and not (np.diff(t) > 0).all():
            first = int(np.argwhere(np.diff(t) <= 0)[0, 0]) + 1
            raise InvalidInputError(f"t must be strictly increasing; frame {first} is not after frame {first - 1}")
        for name, a in (("t", t), ("ergonomics", ergo), ("tips", tips)):
            a.flags.writeable = False
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def sample(self, i: int) -> GloveSample:
        return GloveSample.trusted(float(self.t[i]), self.ergonomics[i], self.tips[i])

    def samples(self) -> Iterator[GloveSample]:
        for i in range(len(self)):
            yield self.sample(i)

    def slice(self, start: int, stop: int) -> GloveTrajectory:
        return GloveTrajectory(self.t[start:stop], self.ergonomics[start:stop], self.tips[start:stop])

    def save(self, path: str | Path) -> Path:
        """Write atomically (a temporary file in the same folder, then rename)."""
        path = Path(path)
        if path.suffix != ".npz":
            raise InvalidInputError(f"glove trajectory files end in .npz, got {path.name!r}")
        return atomic_write(path, lambda f: np.savez(f, t=self.t, ergonomics=self.ergonomics, tips=self.tips))

    @classmethod
    def load(cls, path: str | Path) -> GloveTrajectory:
        path = Path(path)
        if not path.is_file():
            raise GloveFileError(f"glove trajectory {'is a folder' if path.is_dir() else 'not found'}: {path}")
        with open(path, "rb") as f:
            head = f.read(6)
        if head == b"\x93NUMPY":
            raise GloveFileError(f"{path}: a single .npy array; a glove file is an .npz of t, ergonomics and tips")
        if head[:4] != b"PK\x03\x04":  # (np.load would take anything else for a pickle and say so)
            raise GloveFileError(f"{path}: not an .npz file (no zip header); a glove file holds t, ergonomics, tips")
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in ("t", "ergonomics", "tips") if k not in z.files]
                if missing:
                    raise GloveFileError(
                        f"{path}: missing array(s) {missing}; "
                        "a glove file holds t (T,), ergonomics (T, 20), tips (T, 5, 3)"
                    )
                arrays = {k: z[k] for k in ("t", "ergonomics", "tips")}
        except GloveFileError:
            raise
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise GloveFileError(f"{path}: not a readable .npz glove trajectory ({exc})") from exc
        try:
            return cls(**arrays)
        except InvalidInputError as exc:
            raise GloveFileError(f"{path}: {exc}") from exc
