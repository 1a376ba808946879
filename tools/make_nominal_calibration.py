"""Regenerate `calibration/data/nominal.json`: the fit to the synthetic glove's default hand
(seed 0). `tests/test_calibration.py` checks the shipped file equals a fresh fit."""

from __future__ import annotations

from pathlib import Path

from calibration.fit import fit_calibration
from calibration.reference import CALIBRATION_POSTURES
from retarget.synthetic_glove import SyntheticGlove

NOMINAL_PATH = Path(__file__).resolve().parents[1] / "calibration" / "data" / "nominal.json"
NOMINAL_CREATED = "2026-12-14T00:00:00+00:00"


def nominal_fit():
    glove = SyntheticGlove(seed=0)
    captures = {p: glove.hold(p, seconds=1.5) for p in CALIBRATION_POSTURES}
    return fit_calibration(captures, operator="nominal")


def main() -> None:
    cal, report = nominal_fit()
    from dataclasses import replace

    replace(cal, created=NOMINAL_CREATED).save(NOMINAL_PATH)
    print(report.format())
    print(f"wrote {NOMINAL_PATH}")


if __name__ == "__main__":
    main()
