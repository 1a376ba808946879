"""`whirl experiment ladder --quick`: the whole pipeline on a tiny budget (demos through the stand-ins, prior,
online HIL training of each method, autonomous evaluation, report), and its resume."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from tools.experiment import LadderConfig, quick, run_ladder


def test_quick_ladder_runs_reports_and_resumes(tmp_path: Path) -> None:
    cfg = quick(LadderConfig(task="pick_cube"))
    report = run_ladder(cfg, tmp_path, command=["whirl", "experiment", "ladder", "--quick"])
    methods = [row["method"] for row in report["success"]]
    assert methods == ["bc", "resfit", "residual_rl", "whirl"]
    for row in report["success"]:
        assert row["n"] == cfg.n_eval == 2
        assert 0 <= row["successes"] <= row["n"]
        lo, hi = row["wilson95"]
        assert 0.0 <= lo <= row["rate"] <= hi <= 1.0
    assert 0.0 <= report["fisher_one_sided_whirl_vs_residual_rl"]["pooled"] <= 1.0
    seed = report["seeds"][0]
    assert seed["demo_successes"] == cfg.demos  # the expert demonstrates through the real device path
    assert list((tmp_path / "seed0" / "demos").glob("*.mcap"))
    cells = {p.stem for p in (tmp_path / "cells").glob("*.json")}
    assert cells == {"bc_seed0", "resfit_seed0", "residual_rl_seed0", "whirl_seed0"}
    whirl = json.loads((tmp_path / "cells" / "whirl_seed0.json").read_text())
    assert whirl["train"]["transitions"] >= cfg.steps  # tallied at the first episode end past the budget
    assert whirl["learner"]["updates"] > 0
    resfit = json.loads((tmp_path / "cells" / "resfit_seed0.json").read_text())
    assert resfit["train"]["human_transitions"] == 0  # ResFiT trains without the pedal
    for fig in ("rho_k.png", "raw_traces.png"):
        assert (tmp_path / fig).stat().st_size > 5000
    assert list((tmp_path / "tb").glob("whirl_seed0/events.out.tfevents.*"))
    md = (tmp_path / "report.md").read_text()
    assert "WHIRL" in md and "Wilson" in md and "--quick" in md
    # Resume: every cell file exists, so nothing is trained again.
    t0 = time.perf_counter()
    again = run_ladder(cfg, tmp_path)
    assert time.perf_counter() - t0 < 20
    assert again["success"] == report["success"]


def test_ladder_config_errors() -> None:
    with pytest.raises(Exception, match="not simulated"):
        LadderConfig(task="long_horizon")
    with pytest.raises(Exception, match="unknown method"):
        LadderConfig(methods=("dagger",))
    with pytest.raises(Exception, match="seeds must be >= 1"):
        LadderConfig(seeds=0)
