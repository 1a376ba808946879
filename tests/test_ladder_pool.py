"""`whirl experiment pool`: ladder folders pooled into one paired test, against hand-computed counts and p-values,
against the committed reports, and each refusal; and the report's ablation check, held on the common seeds."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from retarget.errors import ConfigError
from tools.cli import main
from tools.ladder_pool import ladder_pool, pool_units, pooled_test
from tools.ladder_report import ablation_on_common_seeds, load_cells

RESULTS = Path(__file__).resolve().parents[1] / "results"


def _cell(method: str, seed: int, outcomes: str, train: list[tuple[int, int]]) -> dict:
    """outcomes: 's'/'f' per evaluation rollout (placement i at x = i); train: (human_steps, steps) per episode."""
    return {
        "method": method,
        "seed": seed,
        "eval": {"successes": outcomes.count("s"), "episodes": len(outcomes)},
        "eval_episodes": [
            {"outcome": "success" if o == "s" else "timeout", "placement": [0.1 * i, 0.0, 0.0]}
            for i, o in enumerate(outcomes)
        ],
        "train_episodes": [{"human_steps": u, "steps": t, "outcome": "success"} for u, t in train],
    }


def _ladder(root: Path, task: str, cells: list[dict]) -> Path:
    (root / "cells").mkdir(parents=True)
    (root / "config.json").write_text(json.dumps({"task": task}))
    for c in cells:
        (root / "cells" / f"{c['method']}_seed{c['seed']}.json").write_text(json.dumps(c))
    return root


def test_units_and_pooled_counts_against_hand_computed_values(tmp_path: Path) -> None:
    # Final rho_k is the step-weighted fraction over the last five episodes: (0+10+0+0+10) / (5 x 100) = 0.04.
    low = [(50, 100)] * 3 + [(0, 100), (10, 100), (0, 100), (0, 100), (10, 100)]
    high = [(0, 100)] * 3 + [(20, 100)] * 5  # 0.2
    level = [(10, 100)] * 5  # 0.1
    cube = _ladder(tmp_path / "cube", "pick_cube", [
        _cell("whirl", 0, "ssfs", low), _cell("residual_rl", 0, "sffs", high),  # whirl only: 1
        _cell("whirl", 1, "sfss", low), _cell("residual_rl", 1, "ssfs", high),  # 1 each way
        _cell("bc", 1, "ssss", []),
    ])  # fmt: skip
    drawer = _ladder(tmp_path / "drawer", "pull_drawer", [
        _cell("whirl", 0, "sss", low), _cell("residual_rl", 0, "fff", [(0, 50)] * 3 + [(30, 50)] * 5),  # 0.6
        _cell("whirl", 2, "ss", level), _cell("residual_rl", 2, "ss", level),
        _cell("whirl", 3, "s", low),  # no residual_rl: not a unit
    ])  # fmt: skip
    units = pool_units([cube, drawer])
    assert [(u.task, u.seed) for u in units] == [("pick_cube", 0), ("pick_cube", 1), ("pull_drawer", 0),
                                                  ("pull_drawer", 2)]  # fmt: skip
    assert [(u.only_a, u.only_b, u.episodes) for u in units] == [(1, 0, 4), (1, 1, 4), (3, 0, 3), (0, 0, 2)]
    assert units[0].final_rho_a == pytest.approx(0.04) and units[0].final_rho_b == pytest.approx(0.2)
    assert units[2].final_rho_b == pytest.approx(0.6) and units[3].final_rho_a == units[3].final_rho_b
    assert units[0].human_steps_a == 170 and units[0].steps_a == 800

    r = pooled_test(units)
    assert (r["successes_a"], r["successes_b"], r["episodes"]) == (3 + 3 + 3 + 2, 2 + 3 + 0 + 2, 13)
    assert (r["only_a"], r["only_b"]) == (5, 1)
    assert r["mcnemar_one_sided"] == pytest.approx(7 / 64)  # P(X >= 5), X ~ Bin(6, 1/2) = (6 + 1) / 64
    assert r["mcnemar_one_sided_b"] == pytest.approx(63 / 64)  # P(X >= 1) = 1 - 1/64
    t = r["takeovers"]
    assert (t["a_lower"], t["a_higher"], t["level"]) == (3, 0, 1)
    assert t["sign_test_one_sided"] == pytest.approx(1 / 8)
    # Differences -0.16, -0.16, -0.56 (the level unit dropped): every rank negative, the exact one-sided p is
    # the one sign assignment of 2^3 with all negative -> 1/8 (the tie between the two 0.16s does not change it).
    assert t["wilcoxon_one_sided"] == pytest.approx(1 / 8)
    assert t["final_rho_mean_a"] == pytest.approx((0.04 * 3 + 0.1) / 4)
    assert t["operator_share_b"] == pytest.approx((100 + 100 + 150 + 50) / (800 + 800 + 400 + 500))

    result = ladder_pool([cube, drawer])
    assert set(result["per_task"]) == {"pick_cube", "pull_drawer"}
    assert result["per_task"]["pick_cube"]["only_a"] == 2 and result["per_task"]["pull_drawer"]["only_a"] == 3
    against_bc = pooled_test(pool_units([cube], "whirl", "bc"))  # bc does not train: no takeover comparison
    assert against_bc["units"] == 1 and against_bc["takeovers"] is None and against_bc["only_b"] == 1


def test_each_refusal_says_what_was_wrong(tmp_path: Path) -> None:
    a = _ladder(tmp_path / "a", "pick_cube", [_cell("whirl", 0, "s", []), _cell("residual_rl", 0, "f", [])])
    b = _ladder(tmp_path / "b", "pick_cube", [_cell("whirl", 0, "s", []), _cell("residual_rl", 0, "s", [])])
    with pytest.raises(ConfigError, match="pick_cube seed 0 is in both .* not independent"):
        pool_units([a, b])
    c = _ladder(tmp_path / "c", "pick_lego", [_cell("whirl", 1, "s", []), _cell("residual_rl", 2, "s", [])])
    with pytest.raises(
        ConfigError, match=r"no seed has both whirl and residual_rl; it has residual_rl \(seeds \[2\]\)"
    ):
        pool_units([c])
    with pytest.raises(ConfigError, match="not a ladder's output folder"):
        pool_units([tmp_path])
    with pytest.raises(ConfigError, match="two different methods.*'whirl' and 'whirl'"):
        pool_units([a], "whirl", "whirl")
    with pytest.raises(ConfigError, match="from bc, resfit.*'sac'"):
        pool_units([a], "sac", "whirl")
    with pytest.raises(ConfigError, match="no ladder folder"):
        pool_units([])
    assert main(["experiment", "pool", str(a), str(b)]) == 2  # (the CLI's status for a refused input)


@pytest.mark.parametrize("folder", ["pull_drawer_relative_hil", "pick_place_relative", "pick_lego_relative"])
def test_one_committed_folder_pools_to_its_own_report(folder: str, tmp_path: Path) -> None:
    out = RESULTS / folder
    if not (out / "report.json").is_file():
        pytest.skip(f"{out} is not in this checkout")
    report = json.loads((out / "report.json").read_text())
    paired = next(p for p in report["paired"] if (p["a"], p["b"]) == ("whirl", "residual_rl"))
    success = {r["method"]: r for r in report["success"]}
    path = tmp_path / "pool.json"
    assert main(["experiment", "pool", str(out), "--json", str(path)]) == 0
    r = json.loads(path.read_text())["pooled"]
    assert (r["only_a"], r["only_b"]) == (paired["only_a"], paired["only_b"])
    assert (r["successes_a"], r["successes_b"]) == (success["whirl"]["successes"], success["residual_rl"]["successes"])
    assert r["takeovers"]["final_rho_mean_a"] == pytest.approx(success["whirl"]["final_rho_k_mean"])
    assert r["takeovers"]["final_rho_mean_b"] == pytest.approx(success["residual_rl"]["final_rho_k_mean"])


def test_the_ablation_check_holds_whirl_ai0_against_the_same_seeds(tmp_path: Path) -> None:
    def rho(x: int) -> list[tuple[int, int]]:  # five episodes of 100 steps, x of them the operator's: rho_k x / 100
        return [(x, 100)] * 5

    # Over seeds 0-2 whirl (0.10) is above residual_rl (0.07), but on seed 2, the one whirl_ai0 ran,
    # whirl 0.02 <= whirl_ai0 0.05 <= residual_rl 0.09: between there.
    out = _ladder(tmp_path / "l", "pick_lego", [
        _cell("whirl", 0, "s", rho(14)), _cell("whirl", 1, "s", rho(14)), _cell("whirl", 2, "s", rho(2)),
        _cell("residual_rl", 0, "s", rho(6)), _cell("residual_rl", 1, "s", rho(6)),
        _cell("residual_rl", 2, "s", rho(9)),
        _cell("whirl_ai0", 2, "s", rho(5)),
    ])  # fmt: skip
    ab = ablation_on_common_seeds(load_cells(out))
    assert ab is not None and ab["seeds"] == [2]
    assert ab["final_rho_k_mean"] == pytest.approx({"whirl": 0.02, "whirl_ai0": 0.05, "residual_rl": 0.09})
    assert ablation_on_common_seeds({k: v for k, v in load_cells(out).items() if k != "whirl_ai0"}) is None


def test_a_reader_that_leaves_the_pipe_ends_the_command_quietly(tmp_path: Path) -> None:
    """`whirl experiment pool ... | head`: no traceback, the JSON written first, exit status 128 + SIGPIPE."""
    out = RESULTS / "pull_drawer_relative_hil"
    if not (out / "report.json").is_file():
        pytest.skip(f"{out} is not in this checkout")
    cmd = [sys.executable, "-m", "tools.cli", "experiment", "pool", str(out), "--json", str(tmp_path / "p.json")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=RESULTS.parent)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # (before the command has imported anything: its first print meets a closed pipe)
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 128 + signal.SIGPIPE, err
    assert "Traceback" not in err and json.loads((tmp_path / "p.json").read_text())["pooled"]["units"] == 11
