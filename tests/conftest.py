from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("WHIRL_SHARED", REPO.parent / "shared"))


@pytest.fixture(scope="session")
def shared() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"reference data not present at {SHARED} (set WHIRL_SHARED to its path)")
    return SHARED


@pytest.fixture(scope="session")
def hand():
    from retarget.leap_model import LeapHandModel

    return LeapHandModel()
