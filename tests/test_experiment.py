"""`whirl experiment ladder --quick`: the whole pipeline on a tiny budget (demos through the stand-ins, prior,
online HIL training of each method, autonomous evaluation, report), and its resume."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from learning.config import PriorConfig
from retarget.errors import ConfigError
from teleop.sim.stage import STAGES
from tools.experiment import LadderConfig, quick, run_ladder


def test_quick_ladder_runs_reports_and_resumes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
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
    assert seed["demo_successes"] == cfg.n_demos  # the expert demonstrates through the real device path
    assert list((tmp_path / "seed0" / "demos").glob("*.mcap"))
    cells = {p.stem for p in (tmp_path / "cells").glob("*.json")}
    assert cells == {"bc_seed0", "resfit_seed0", "residual_rl_seed0", "whirl_seed0"}
    whirl = json.loads((tmp_path / "cells" / "whirl_seed0.json").read_text())
    assert whirl["train"]["transitions"] >= cfg.steps  # tallied at the first episode end past the budget
    assert whirl["learner"]["updates"] > 0 and whirl["learner"]["dropped_non_finite"] == 0
    # the evaluation measured how much of its range each learned residual used; bc's is the prior (none)
    usage = report["residual_usage"]
    assert set(usage) == {"resfit", "residual_rl", "whirl"} and usage["whirl"]["0"]["steps"] > 0
    check = report["pedal_check"]
    assert set(check) <= {"residual_rl", "whirl"}  # the methods with an operator at the pedal (if it pressed)
    assert all(c["label_runs"] <= c["operator_presses"] for per in check.values() for c in per.values())
    assert not check or "every run of labelled steps had a press." in (tmp_path / "report.md").read_text()
    assert 0.0 <= usage["whirl"]["0"]["arm_mean"] <= 1.0 and 0.0 <= usage["whirl"]["0"]["synergy_mean"] <= 1.5
    prepared_file = tmp_path / "seed0" / "prepared.json"
    bc = json.loads((tmp_path / "cells" / "bc_seed0.json").read_text())
    assert bc["residual_usage"]["arm_mean"] == 0.0 and bc["residual_usage"]["synergy_mean"] == pytest.approx(
        0, abs=1e-9
    )
    assert "Residual use in the evaluation" in (tmp_path / "report.md").read_text()
    # every evaluation rollout says how far it got; the report counts where the failures stopped
    assert all(e["stage"] in STAGES for e in bc["eval_episodes"])
    # --quick's episodes are 100 steps long (the demonstrations the task's 300), and the report says so
    assert cfg.horizon == 100 and max(e["steps"] for e in bc["eval_episodes"]) <= 100
    assert "training and evaluation episodes of 100 steps" in (tmp_path / "report.md").read_text()
    for m, counts in report["failure_stages"].items():
        cell_eps = json.loads((tmp_path / "cells" / f"{m}_seed0.json").read_text())["eval_episodes"]
        assert counts["failed"] == sum(e["outcome"] != "success" for e in cell_eps) == sum(counts[s] for s in STAGES)
    resfit = json.loads((tmp_path / "cells" / "resfit_seed0.json").read_text())
    assert resfit["train"]["human_transitions"] == 0  # ResFiT trains without the pedal
    for fig in ("rho_k.png", "raw_traces.png"):
        assert (tmp_path / fig).stat().st_size > 5000
    assert list((tmp_path / "tb").glob("whirl_seed0/events.out.tfevents.*"))
    md = (tmp_path / "report.md").read_text()
    assert "WHIRL" in md and "Wilson" in md and "--quick" in md
    assert report["physics_faults"] == {"train": 0, "eval": 0}  # counted, and none on the nominal cube
    assert "Physics faults (the simulation diverged; the episode ended as `fault`): 0 training, 0 evaluation" in md
    # Resume: every cell file exists, so nothing is trained, evaluated or prepared again.
    kept = [p for p in tmp_path.rglob("*") if p.suffix in (".pt", ".npz") or "cells" in p.parts]
    written = {p: p.stat().st_mtime_ns for p in kept}
    assert any(p.suffix == ".pt" for p in written) and any("cells" in p.parts for p in written)
    again = run_ladder(cfg, tmp_path)
    assert {p: p.stat().st_mtime_ns for p in written} == written
    assert again["success"] == report["success"]
    # A cell from before the residual's use was measured: its evaluation is re-run from the saved agent to add it,
    # with the same outcomes (the evaluation is deterministic).
    cell = tmp_path / "cells" / "whirl_seed0.json"
    old = json.loads(cell.read_text())
    cell.write_text(json.dumps({k: v for k, v in old.items() if k != "residual_usage"}))
    filled = run_ladder(cfg, tmp_path)
    new = json.loads(cell.read_text())
    assert new["reeval_same_outcomes"] is True and new["residual_usage"] == old["residual_usage"]
    assert filled["success"] == report["success"]
    # Each call on the folder is logged; the report gives each one's wall time and their sum.
    calls = filled["invocations"]
    assert [len(c["cells"]) for c in calls] == [4, 0, 0] and calls[0]["command"][-1] == "--quick"
    assert calls[0]["wall_s"] == report["wall_s"] and calls[-1]["wall_s"] == filled["wall_s"]
    total = sum(c["wall_s"] for c in calls) / 60
    assert f"Wall time: {total:.1f} min over 3 invocations" in (tmp_path / "report.md").read_text()
    # The critics' diagnosis: one row per trained cell, finite, the penalty's gradient as configured.
    from tools.cli import main
    from tools.ladder_diagnose import diagnose

    assert main(["experiment", "diagnose", "--output", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "diagnose.json").read_text())
    assert sorted(r["method"] for r in rows) == ["resfit", "residual_rl", "whirl"]
    for r in rows:
        assert np.isfinite(r["grad_p50"]) and r["penalty_grad_full"] == pytest.approx(2 * 7e4 * 1.5e-3**2)
        assert r["cos_mean"] is None or -1.0 <= r["cos_mean"] <= 1.0
        assert all(0.0 <= r[k][p] <= 1.0 for k in ("use_init", "use_trained") for p in ("arm", "synergy"))
        assert len(r["init_trained_corr"]) == 6 + 3
        assert np.isfinite(r["hand_grad_p50"]) and r["hand_penalty_grad_full"] == pytest.approx(2 * 5.0 * 0.25**2)
        assert r["hand_cos_close"] is None or -1.0 <= r["hand_cos_close"] <= 1.0
    # every method of a seed starts from the same actor (seeded by the seed), so from the same residual
    assert rows[0]["use_init"] == rows[1]["use_init"] == rows[2]["use_init"]
    assert main(["experiment", "report", "--output", str(tmp_path)]) == 0  # the report shows the diagnosis
    shown = json.loads((tmp_path / "report.json").read_text())["diagnose"]
    assert [(d["method"], d["seed"]) for d in shown] == [("resfit", 0), ("residual_rl", 0), ("whirl", 0)]
    assert "The critics' pull on each residual" in (tmp_path / "report.md").read_text()
    with pytest.raises(Exception, match="no trained cells"):
        diagnose(tmp_path / "seed0")
    # Every method of a seed is evaluated on the same placements, whatever the policy did before: the rollouts
    # are paired, and the report says so and compares them pair by pair.
    evals = {m: json.loads((tmp_path / "cells" / f"{m}_seed0.json").read_text())["eval_episodes"] for m in methods}
    placed = {m: [e["placement"] for e in eps] for m, eps in evals.items()}
    assert all(len(p) == 7 for p in placed["bc"]) and placed["bc"][0] != placed["bc"][1]  # the cube's pose
    assert all(placed[m] == placed["bc"] for m in methods)
    paired = {(c["a"], c["b"]): c for c in report["paired"]}
    assert set(paired) == {("whirl", "residual_rl"), ("whirl", "bc"), ("residual_rl", "bc"), ("resfit", "bc"),
                           ("whirl", "resfit")}  # fmt: skip
    for (a, b), c in paired.items():
        win = {m: [e["outcome"] == "success" for e in evals[m]] for m in (a, b)}
        assert c["placements"] == "matched" and c["mismatched"] == 0
        assert c["only_a"] == sum(x and not y for x, y in zip(win[a], win[b], strict=True))
        assert c["only_a"] + c["only_b"] + c["both"] + c["neither"] == cfg.n_eval
    assert "## Paired on the same rollouts" in (tmp_path / "report.md").read_text()
    # Which part of each trained residual matters: the same rollouts with only the arm's, then only the hand's.
    from tools.residual_parts import residual_parts

    parts = {(r["method"], r["variant"]): r for r in residual_parts(tmp_path, methods=("whirl",), jobs=2)["cells"]}
    assert set(parts) == {("whirl", "arm_only"), ("whirl", "hand_only")}
    for (m, v), r in parts.items():
        assert r["episodes"] == cfg.n_eval and len(r["outcomes"]) == cfg.n_eval
        dropped = r["residual_usage"]["synergy_mean" if v == "arm_only" else "arm_mean"]
        assert dropped == pytest.approx(0.0, abs=1e-6), (m, v)  # the dropped part really is absent
    with pytest.raises(ConfigError, match=r"no trained cells of \['whirl_ai0'\].*trained methods there"):
        residual_parts(tmp_path, methods=("whirl_ai0",))
    # The intervention head scored on new HIL rollouts of the trained whirl cell, against its initialisation.
    from tools.intervention_head import intervention_head

    (head,) = intervention_head(tmp_path, episodes=1, jobs=1)["cells"]
    assert (head["method"], head["seed"], head["episodes"]) == ("whirl", 0, 1) and head["steps"] > 0
    assert head["init"]["steps"] == head["steps"]  # (the same rollouts, scored by the untrained model)
    assert head["wall_s"] > 0.0  # (what scoring a cell cost)
    # --steer on a scored cell runs only the steering rollouts, every policy on the same placements.
    (steered,) = intervention_head(tmp_path, episodes=1, jobs=1, steer=1, steer_steps=2)["cells"]
    assert {k: v for k, v in steered.items() if k != "steer"} == head  # (the scores are kept, not measured again)
    assert set(steered["steer"]) == {"prior", "trained", "head_greedy", "wm_greedy"}
    assert [steered["steer"][k].get("greedy_steps") for k in steered["steer"]] == [None, None, 2, 2]
    # other Adam steps redo the greedy rollouts only
    (resteered,) = intervention_head(tmp_path, episodes=1, jobs=1, steer=1, steer_steps=1)["cells"]
    assert all(resteered["steer"][k] == steered["steer"][k] for k in ("prior", "trained"))
    assert [resteered["steer"][k]["greedy_steps"] for k in ("head_greedy", "wm_greedy")] == [1, 1]
    with pytest.raises(ConfigError, match="steer_steps must be >= 1"):
        intervention_head(tmp_path, steer=1, steer_steps=0)
    placements = [r["placements"] for r in steered["steer"].values()]
    assert all(r["episodes"] == 1 and r["wall_s"] > 0.0 for r in steered["steer"].values())
    assert all(p == placements[0] for p in placements) and len(placements[0]) == 1
    for s in (head, head["init"]):
        assert all(s[k] is None or 0.0 <= s[k] <= 1.0 for k in ("auc_next", "auc_within", "auc_u_within"))
    # The placebo: the prior plus an untrained residual scaled to the trained residuals' use (on the demonstration
    # states; its own use in the evaluation is measured and comes out near it).
    from tools.placebo import placebo, trained_usage

    arm_use, syn_use = trained_usage(tmp_path)
    usages = [report["residual_usage"][m]["0"] for m in ("resfit", "residual_rl", "whirl")]
    assert arm_use == pytest.approx(np.mean([u["arm_mean"] for u in usages]))
    (draw,) = placebo(tmp_path, draws=1, jobs=1)["draws"]
    assert draw["episodes"] == cfg.n_eval and draw["target_use"] == {"arm": arm_use, "synergy": syn_use}
    assert 0.5 * arm_use < draw["residual_usage"]["arm_mean"] < 2.0 * arm_use
    assert 0.5 * syn_use < draw["residual_usage"]["synergy_mean"] < 2.0 * syn_use
    import tools.placebo as pl

    def no_rerun(*args):  # type: ignore[no-untyped-def]
        raise AssertionError(f"evaluated a measured draw again: {args}")

    monkeypatch.setattr(pl, "evaluate_placebo", no_rerun)
    assert placebo(tmp_path, draws=1, jobs=1)["draws"] == [draw]  # a measured draw is kept
    # A draw added later is scaled as the first was, though the trained cells' use has changed since (a seed added).
    cell = tmp_path / "cells" / "whirl_seed0.json"
    kept = cell.read_text()
    grown = json.loads(kept)
    grown["residual_usage"]["arm_mean"] += 0.1
    cell.write_text(json.dumps(grown))
    assert trained_usage(tmp_path) != (arm_use, syn_use)
    asked = []

    def record(out, s, d, a, y):  # type: ignore[no-untyped-def]
        asked.append((s, d, a, y))
        return {**draw, "draw": d}

    monkeypatch.setattr(pl, "evaluate_placebo", record)
    placebo(tmp_path, draws=2, jobs=1)
    assert asked == [(0, 1, arm_use, syn_use)]
    with pytest.raises(ConfigError, match="placebo.json holds draws at arm"):
        placebo(tmp_path, draws=3, jobs=1, arm=0.5, synergy=0.5)
    cell.write_text(kept)
    (tmp_path / "placebo.json").write_text(json.dumps({"draws": [draw]}))
    monkeypatch.undo()
    with pytest.raises(ConfigError, match=r"the arm residual use must be in \(0, 1\)"):
        placebo(tmp_path, draws=2, arm=1.5, synergy=0.1)
    # The report rewritten from the cells shows it, keeping the run's command and versions.
    from tools.ladder_report import rewrite_report

    before_rewrite = json.loads((tmp_path / "report.json").read_text())
    rewritten = rewrite_report(tmp_path)
    assert all(rewritten[k] == before_rewrite[k] for k in ("versions", "command", "wall_s"))
    assert rewritten["report_rewritten"]["git_commit"] and rewritten["success"] == report["success"]
    assert [r["method"] for r in rewritten["residual_parts"]] == ["whirl"]
    assert rewritten["residual_parts"][0]["both"] == [report["success"][3]["successes"]]
    assert "## Which part of the residual" in (tmp_path / "report.md").read_text()
    assert rewritten["placebo"][0]["successes"] == [draw["successes"]]
    assert "## Placebo" in (tmp_path / "report.md").read_text()
    with pytest.raises(ConfigError, match="no report.json to rewrite"):
        rewrite_report(tmp_path / "seed0")
    # A damaged or missing cell is named and the report left as it was (it held 4 rows; it would hold fewer).
    report_md = (tmp_path / "report.md").read_text()
    bc_cell = tmp_path / "cells" / "bc_seed0.json"
    kept_cell = bc_cell.read_text()
    bc_cell.write_text('{"method": "bc"')
    with pytest.raises(ConfigError, match="bc_seed0.json is unreadable .*redo that cell"):
        rewrite_report(tmp_path)
    bc_cell.unlink()
    with pytest.raises(ConfigError, match=r"cells lacks cells the report holds \(bc_seed0\)"):
        rewrite_report(tmp_path)
    assert (tmp_path / "report.md").read_text() == report_md
    bc_cell.write_text('{"method": "bc", "seed": 0}')  # (readable, but not a cell: no evaluation)
    with pytest.raises(ConfigError, match="bc_seed0.json is unreadable \\(KeyError\\)"):
        rewrite_report(tmp_path)
    bc_cell.write_text(kept_cell)
    for name in ("placebo.json", "config.json"):  # a control's record, the ladder's config: named, not skipped
        f = tmp_path / name
        kept = f.read_text()
        f.write_text(kept[: len(kept) // 2])
        with pytest.raises(ConfigError, match=f"{name} (is unreadable|is not a readable ladder config)"):
            rewrite_report(tmp_path)
        f.write_text(kept)
    assert (tmp_path / "report.md").read_text() == report_md
    # The prior's fit-to-fit spread: fit seed 0 is the ladder's own prior (seed 0), so it reproduces the bc cell.
    from tools.prior_spread import prior_spread

    spread = prior_spread(tmp_path, fits=2, jobs=2)["0"]
    bc_eval = json.loads((tmp_path / "cells" / "bc_seed0.json").read_text())["eval"]
    assert [r["fit_seed"] for r in spread] == [0, 1] and spread[0]["successes"] == bc_eval["successes"]
    for r in spread:  # where each fit's failures stopped, as the report counts them for the bc cell
        assert (r["failure_stages"] or {"failed": 0})["failed"] == r["episodes"] - r["successes"]
    assert spread[0]["failure_stages"] == report["failure_stages"].get("bc")
    assert spread[0]["final_loss"] == pytest.approx(json.loads(prepared_file.read_text())["prior_final_loss"])
    assert json.loads((tmp_path / "prior_spread.json").read_text())["0"][1]["episodes"] == cfg.n_eval
    import tools.prior_spread as ps

    def no_refit(*args):  # type: ignore[no-untyped-def]
        raise AssertionError(f"refitted a measured fit: {args}")

    monkeypatch.setattr(ps, "fit_and_evaluate", no_refit)
    assert prior_spread(tmp_path, fits=2, jobs=1)["0"] == spread  # measured fits are kept, not refitted
    monkeypatch.undo()
    with pytest.raises(ConfigError, match="not a ladder's output folder"):
        prior_spread(tmp_path / "cells")
    # Damage after the fact (writes are atomic, so only outside hands truncate): an unreadable cell file or
    # saved agent is trained again, an unreadable seed preparation redone, with the seeded, same results.
    # (resfit and bc, the cheapest cells to train again; whirl's file stays as it is)
    (tmp_path / "cells" / "bc_seed0.json").write_text('{"seed": 0, "meth')
    resfit_cell = tmp_path / "cells" / "resfit_seed0.json"
    resfit_cell.write_text(json.dumps({k: v for k, v in resfit.items() if k != "residual_usage"}))
    pt = resfit_cell.with_suffix(".pt")
    pt.write_bytes(pt.read_bytes()[:1000])
    prepared = tmp_path / "seed0" / "prepared.json"
    before = json.loads(prepared.read_text())
    prepared.write_text("{")
    healed = run_ladder(cfg, tmp_path)

    def outcomes(rep):  # type: ignore[no-untyped-def]
        return [{k: v for k, v in row.items() if k != "train_wall_s"} for row in rep["success"]]

    assert outcomes(healed) == outcomes(report)
    assert healed["prior_spread"]["0"] == spread  # the report shows the prior's spread once it was measured
    assert f"| {spread[0]['successes']}/2, {spread[1]['successes']}/2 |" in (tmp_path / "report.md").read_text()
    after = json.loads(prepared.read_text())
    assert after["demo_transitions"] == before["demo_transitions"]
    assert after["prior_final_loss"] == pytest.approx(before["prior_final_loss"])
    assert len(list((tmp_path / "seed0" / "demos").glob("*.mcap"))) == 1  # the new session only
    for m in ("resfit", "whirl"):
        assert "residual_usage" in json.loads((tmp_path / "cells" / f"{m}_seed0.json").read_text())
    # A resume that would mix settings is refused, naming what changed; the run's own changes are free.
    with pytest.raises(ConfigError, match=rf"steps: {cfg.steps} -> {cfg.steps + 1}.*only seeds, first_seed, methods"):
        run_ladder(dataclasses.replace(cfg, steps=cfg.steps + 1), tmp_path)
    assert run_ladder(dataclasses.replace(cfg, methods=("bc",)), tmp_path)["success"][0]["method"] == "bc"
    # A config.json from before `prior_relative` is read as what those runs did (absolute prior targets), so a
    # resume with today's default is refused.
    from tools.experiment import load_ladder_config

    conf = tmp_path / "config.json"
    conf.write_text(json.dumps({k: v for k, v in json.loads(conf.read_text()).items() if k != "prior_relative"}))
    assert load_ladder_config(tmp_path).prior_relative is False
    with pytest.raises(ConfigError, match=r"prior_relative: False -> True"):
        run_ladder(cfg, tmp_path)
    # Likewise `prior_objects`: read as (0,), which is pick_cube's own, so it alone does not block a resume.
    conf.write_text(json.dumps({k: v for k, v in json.loads(conf.read_text()).items() if k != "prior_objects"}))
    assert load_ladder_config(tmp_path).prior_objects == (0,)
    with pytest.raises(ConfigError, match=r"holds a ladder run with other settings \(prior_relative: False -> True\);"):
        run_ladder(cfg, tmp_path)


def test_pedal_check_flags_label_runs_without_presses() -> None:
    from tools.ladder_report import pedal_check

    def cell(runs: list[int], presses: dict[str, int]) -> dict[str, object]:
        return {"train": {"operator_takeovers": presses}, "train_episodes": [{"takeovers": n} for n in runs]}

    cells = {
        "resfit": {0: cell([0, 0], {"workspace": 0, "drop": 0, "miss": 0, "demo": 0})},  # operator off: not checked
        "bc": {0: {"train": {}, "train_episodes": []}},  # not trained
        "whirl": {
            0: cell([1, 0, 2], {"workspace": 2, "drop": 1, "miss": 1, "demo": 0}),  # a press left no label: fine
            1: cell([1, 1, 1, 1], {"workspace": 1, "drop": 0, "miss": 0, "demo": 0}),  # the pedal stayed down
        },
    }
    assert pedal_check(cells, ["bc", "resfit", "whirl"]) == {
        "whirl": {"0": {"label_runs": 3, "operator_presses": 4}, "1": {"label_runs": 4, "operator_presses": 1}}
    }


def test_paired_comparison_counts_pairs_and_checks_placements() -> None:
    from tools.ladder_report import paired_comparison

    def ep(ok: bool, place: list[float] | None = None) -> dict[str, object]:
        return {"outcome": "success" if ok else "timeout", "placement": place or []}

    cells = {
        "whirl": {0: {"eval_episodes": [ep(True, [0.1]), ep(True, [0.2]), ep(False, [0.3]), ep(True, [0.4])]},
                  1: {"eval_episodes": [ep(True), ep(False)]}},
        "residual_rl": {0: {"eval_episodes": [ep(False, [0.1]), ep(True, [0.2]), ep(False, [0.3]), ep(False, [9.0])]},
                        1: {"eval_episodes": [ep(False), ep(True)]},
                        2: {"eval_episodes": [ep(True)]}},  # no whirl cell for seed 2: not paired
    }  # fmt: skip
    c = paired_comparison(cells, "whirl", "residual_rl")
    # seed 0: the last rollouts were put elsewhere, so they are no pair; seed 1 recorded no placements
    assert (c["only_a"], c["only_b"], c["both"], c["neither"], c["mismatched"]) == (2, 1, 1, 1, 1)
    assert c["placements"] == "MISMATCHED" and c["mcnemar_one_sided"] == pytest.approx(0.5)  # P(X >= 2 | 3)
    cells["whirl"][0]["eval_episodes"][3] = ep(True, [9.0])
    c = paired_comparison(cells, "whirl", "residual_rl")
    assert c["placements"] == "not recorded" and (c["only_a"], c["mismatched"]) == (3, 0)
    del cells["whirl"][1], cells["residual_rl"][1]
    assert paired_comparison(cells, "whirl", "residual_rl")["placements"] == "matched"


def test_failure_phases_tally_the_failed_rollouts_by_task_stage() -> None:
    from tools.ladder_report import failure_phases

    def ep(outcome: str, phase: str = "") -> dict[str, str]:
        return {"outcome": outcome, "phase": phase}

    cells = {
        "bc": {0: {"eval_episodes": [ep("success", "done"), ep("timeout", "place"), ep("failure", "pull")]},
               1: {"eval_episodes": [ep("timeout", "place"), ep("timeout", "close")]}},
        "whirl": {0: {"eval_episodes": [ep("timeout")]}},  # a task without stages: nothing to tally
    }  # fmt: skip
    assert failure_phases(cells, ["bc", "whirl"]) == {"bc": {"place": 2, "pull": 1, "close": 1}}


def test_ladder_config_errors() -> None:
    with pytest.raises(Exception, match="not simulated"):
        LadderConfig(task="open_door")  # not a task of the paper: not simulated
    with pytest.raises(Exception, match="unknown method"):
        LadderConfig(methods=("dagger",))
    with pytest.raises(Exception, match="seeds must be >= 1"):
        LadderConfig(seeds=0)
    with pytest.raises(Exception, match="penalty_anneal must be >= 0"):
        LadderConfig(penalty_anneal=-1)
    with pytest.raises(ConfigError, match=r"penalty_anneal_start \(4000\) needs an anneal: give --penalty-anneal"):
        LadderConfig(penalty_anneal_start=4000)
    with pytest.raises(ConfigError, match="penalty_anneal_start must be >= 0 updates, got -1"):
        LadderConfig(penalty_anneal=10, penalty_anneal_start=-1)
    with pytest.raises(Exception, match=r"arm_scale must be in \(0, 0.1\]"):
        LadderConfig(arm_scale=0.0)
    with pytest.raises(ConfigError, match=r"alpha_arm \(--alpha-arm\) is an L2 penalty weight >= 0, got -1.0"):
        LadderConfig(alpha_arm=-1.0)
    with pytest.raises(ConfigError, match=r"alpha_hand \(--alpha-hand\) is an L2 penalty weight >= 0, got nan"):
        LadderConfig(alpha_hand=float("nan"))
    from learning.config import ResidualConfig

    with pytest.raises(ConfigError, match="alpha_arm and alpha_hand .* must be >= 0, got 70000.0, -5.0"):
        ResidualConfig(alpha_hand=-5.0)
    with pytest.raises(ConfigError, match="arm_scale, synergy_scale and hand_scale must be > 0"):
        ResidualConfig(synergy_scale=0.0)


def _captured_ladder_configs(monkeypatch: pytest.MonkeyPatch) -> list[LadderConfig]:
    """`whirl experiment ladder` records the config it would run here instead of running it."""
    import tools.experiment as ex

    seen: list[LadderConfig] = []

    def fake_run(cfg: LadderConfig, out, command=None):  # type: ignore[no-untyped-def]
        seen.append(cfg)
        (Path(out) / "report.md").write_text("")
        return {"success": []}

    monkeypatch.setattr(ex, "run_ladder", fake_run)
    return seen


def test_ladder_cli_prior_targets(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from tools.cli import main

    seen = _captured_ladder_configs(monkeypatch)
    for flag, relative in ((["--prior-targets", "absolute"], False), ([], True)):
        assert main(["experiment", "ladder", "--task", "pick_cube", *flag, "--output", str(tmp_path)]) == 1
        assert seen[-1].prior_relative is relative
    with pytest.raises(SystemExit):  # argparse names the valid choices
        main(["experiment", "ladder", "--prior-targets", "object", "--output", str(tmp_path)])
    # The positions the prior measures from the flange: the task's by default, or as given.
    for task, flag, objects in (
        ("long_horizon", [], (0, 4)), ("pull_drawer", [], (0,)), ("long_horizon", ["--prior-objects", "0"], (0,)),
        ("pick_cube", ["--prior-objects", "0,4"], (0, 4)),
    ):  # fmt: skip
        assert main(["experiment", "ladder", "--task", task, *flag, "--output", str(tmp_path)]) == 1
        assert seen[-1].prior_objects == objects
        assert seen[-1].prior_config(PriorConfig()).objects == objects
    with pytest.raises(SystemExit):
        main(["experiment", "ladder", "--prior-objects", "0,x", "--output", str(tmp_path)])
    with pytest.raises(ConfigError, match="objects must be distinct task-state indices >= 0"):
        LadderConfig(prior_objects=(0, 0))
    # a position past the task's state is refused at once, not when the prior is fit after the demonstrations
    with pytest.raises(ConfigError, match=r"pull_drawer's task state has 4 entries, so a position \(3 entries\) "
                                          r"starts at 0..1; the task's own: \(0,\)"):  # fmt: skip
        LadderConfig(task="pull_drawer", prior_objects=(0, 4))
    assert LadderConfig(task="long_horizon", prior_objects=(0, 8)).prior_objects == (0, 8)
    with pytest.raises(ConfigError, match="long_horizon's task state has 11 entries"):
        LadderConfig(task="long_horizon", prior_objects=(9,))


def test_ladder_cli_observations_and_horizon(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    """--cameras, --no-task-state, --prior-hide and --horizon reach the ladder's config (and its prior's); bad
    values are refused before anything runs."""
    from tools.cli import main

    seen = _captured_ladder_configs(monkeypatch)
    argv = ["experiment", "ladder", "--output", str(tmp_path)]
    assert main(argv) == 1
    assert (seen[-1].cameras, seen[-1].task_state, seen[-1].prior_hide, seen[-1].horizon) == ((), True, (), None)
    flags = ["--cameras", "wrist,front", "--no-task-state", "--prior-hide", "arm_q,arm_dq", "--horizon", "120"]
    assert main([*argv, *flags]) == 1
    cfg = seen[-1]
    assert (cfg.cameras, cfg.task_state, cfg.prior_hide, cfg.horizon) == (
        ("wrist", "front"),
        False,
        ("arm_q", "arm_dq"),
        120,
    )
    prior = cfg.prior_config(PriorConfig())
    assert prior.images.cameras == ("wrist", "front") and prior.hide == ("arm_q", "arm_dq")
    session = cfg.eval_session(0, "bc")
    assert (session.cameras, session.task_state, session.horizon) == (("wrist", "front"), False, 120)
    for bad, message in (
        (["--cameras", "wrist,wrist"], "cameras must be distinct"),
        (["--prior-hide", "velocity"], r"hide: \['velocity'\] unknown"),
        (["--horizon", "0"], "horizon must be None .* or >= 1 steps, got 0"),
    ):
        assert main([*argv, *bad]) == 2  # a typed error, printed
        assert re.search(message, capsys.readouterr().err), bad


def test_quick_fills_only_the_budget_flags_not_given(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from tools.cli import main

    seen = _captured_ladder_configs(monkeypatch)
    argv = ["experiment", "ladder", "--quick", "--output", str(tmp_path)]
    main(argv)
    c = seen[-1]
    assert (c.seeds, c.demos, c.prior_steps, c.steps, c.eval_episodes, c.horizon) == (1, 2, 64, 60, 2, 100)
    main([*argv, "--horizon", "50", "--eval-episodes", "1", "--seeds", "2", "--steps", "30"])
    c = seen[-1]
    assert (c.seeds, c.demos, c.prior_steps, c.steps, c.eval_episodes, c.horizon) == (2, 2, 64, 30, 1, 50)
    main(argv[:2] + argv[3:])  # (no --quick: the config's defaults)
    c = seen[-1]
    assert (c.seeds, c.prior_steps, c.steps, c.horizon) == (3, 2000, 8000, None)


def test_progress_reads_the_session_episode_log(capsys) -> None:  # type: ignore[no-untyped-def]
    from types import SimpleNamespace

    from teleop.episode import Outcome
    from tools.experiment import _Progress
    from tools.sim_session import EpisodeLog

    log = EpisodeLog(10, None, None, on_episode=_Progress("whirl seed 0", 100, SimpleNamespace(updates=40), every=2))
    for k, label in enumerate((0, 1, 1, 0)):  # two episodes of 2 steps: u = 1, then u = 1 and a success
        log.transition(SimpleNamespace(label=label))  # type: ignore[arg-type]
        if k % 2:
            log.episode_end(0.0, k // 2, Outcome.SUCCESS if k == 3 else Outcome.TIMEOUT, 2)
    err = capsys.readouterr().err
    assert "whirl seed 0: episode 2, 4/100 steps, last 2: success 50%, intervention 0.500" in err


def test_a_folder_from_before_the_invocation_log_starts_it_with_its_last_call(tmp_path: Path) -> None:
    from tools.experiment import read_invocations, record_invocation

    old = {"wall_s": 3252.0, "command": ["whirl", "experiment", "ladder"], "versions": {"git_commit": "e06e1ae"}}
    (tmp_path / "report.json").write_text(json.dumps(old))
    record_invocation(
        tmp_path, ["whirl", "experiment", "ladder", "--ablations"], 2310.0, ["whirl_ai0_seed0"], "b5c6e67"
    )
    calls = read_invocations(tmp_path)
    assert [(c["wall_s"], c.get("from_report", False), c["cells"]) for c in calls] == [
        (3252.0, True, None), (2310.0, False, ["whirl_ai0_seed0"])
    ]  # fmt: skip
    assert [c["git_commit"] for c in calls] == ["e06e1ae", "b5c6e67"] and calls[1]["command"][-1] == "--ablations"


def test_a_ladder_call_that_fails_is_logged_with_its_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import tools.experiment as ex
    from tools.experiment import read_invocations
    from tools.ladder_report import _wall_text

    def no_demonstrations(cfg, seed, out):  # type: ignore[no-untyped-def]
        raise ConfigError(f"seed {seed}: the expert succeeded in none of 60 demonstrations")

    monkeypatch.setattr(ex, "prepare_seed", no_demonstrations)
    cfg = dataclasses.replace(quick(LadderConfig(task="pick_cube")), jobs=1, first_seed=3)
    with pytest.raises(ConfigError, match="none of 60"):
        run_ladder(cfg, tmp_path, command=["whirl", "experiment", "ladder", "--first-seed", "3"])
    (call,) = read_invocations(tmp_path)
    assert call["cells"] == [] and call["wall_s"] >= 0.0 and call["command"][-1] == "3"
    assert call["error"] == "ConfigError: seed 3: the expert succeeded in none of 60 demonstrations"
    ok = {"command": ["whirl"], "git_commit": "0495d4c", "wall_s": 600.0, "cells": ["whirl_seed4"]}
    text = _wall_text({"wall_s": 600.0, "invocations": [{**call, "wall_s": 300.0, "git_commit": "0495d4c"}, ok]})
    each = "5.0 min at 0495d4c (0 cells) (failed), 10.0 min at 0495d4c (1 cells)"
    assert text == f"Wall time: 15.0 min over 2 invocations ({each})."


def test_a_failed_cell_lets_the_others_run_then_is_raised(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    import tools.experiment as ex
    from tools.experiment import read_invocations

    ran: list[tuple[int, str]] = []

    def cell(cfg, seed, method, out):  # type: ignore[no-untyped-def]
        ran.append((seed, method))
        if (seed, method) == (0, "residual_rl"):
            raise ValueError("a bug in one cell")
        return {"eval": {"successes": 1, "episodes": 2}}

    monkeypatch.setattr(ex, "prepare_seed", lambda cfg, seed, out: {})
    monkeypatch.setattr(ex, "run_cell", cell)
    cfg = dataclasses.replace(quick(LadderConfig(task="pick_cube")), jobs=1, seeds=2)
    with pytest.raises(ValueError, match="a bug in one cell"):
        run_ladder(cfg, tmp_path, command=["whirl", "experiment", "ladder"])
    assert len(ran) == 8 and set(ran) == {(s, m) for s in (0, 1) for m in ("bc", "resfit", "residual_rl", "whirl")}
    err = capsys.readouterr().err
    assert "cell residual_rl seed 0 FAILED: ValueError: a bug in one cell" in err
    assert "1 of 8 cells failed (residual_rl seed 0); the others are done" in err
    assert read_invocations(tmp_path)[0]["error"] == "ValueError: a bug in one cell"


def test_a_ladder_killed_with_sigterm_is_logged(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import os
    import signal
    import threading

    import tools.experiment as ex
    from tools.experiment import read_invocations
    from tools.worker_pool import Terminated

    if threading.current_thread() is not threading.main_thread():  # (the SIGTERM would end the test process)
        pytest.skip("signal handlers are set from the main thread only")

    def killed(cfg, seed, out):  # type: ignore[no-untyped-def]
        os.kill(os.getpid(), signal.SIGTERM)  # (`kill PID` on the ladder)
        raise AssertionError("SIGTERM did not interrupt the ladder")

    monkeypatch.setattr(ex, "prepare_seed", killed)
    cfg = dataclasses.replace(quick(LadderConfig(task="pick_cube")), jobs=1)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Terminated):
        run_ladder(cfg, tmp_path, command=["whirl", "experiment", "ladder"])
    (call,) = read_invocations(tmp_path)
    assert call["error"] == "Terminated: signal SIGTERM" and call["cells"] == []
    assert signal.getsignal(signal.SIGTERM) is before  # (the handler is the ladder's only while it runs)


def test_the_report_names_the_seeds_the_folder_holds() -> None:
    from tools.ladder_report import _seeds_text

    cfg = {"seeds": 2, "first_seed": 0}  # a folder merged from seeds 0 and 2: the last call's range is wrong
    assert _seeds_text({"config": cfg, "seeds": [{"seed": 2}, {"seed": 0}]}) == "Seeds 0, 2"
    assert _seeds_text({"config": cfg, "seeds": [{"seed": 4}]}) == "Seed 4"
    assert _seeds_text({"config": cfg, "seeds": []}) == "Seeds 2 (from 0)"  # nothing prepared yet


def test_the_penalty_anneal_holds_then_falls(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from learning.config import ResidualConfig

    assert [ResidualConfig().penalty_factor(u) for u in (0, 10**6)] == [1.0, 1.0]  # no anneal
    res = ResidualConfig(penalty_anneal_updates=4000, penalty_anneal_start=2000)
    assert [res.penalty_factor(u) for u in (0, 2000, 3000, 5000, 6000, 9000)] == [1.0, 1.0, 0.75, 0.25, 0.0, 0.0]
    assert ResidualConfig(penalty_anneal_updates=100).penalty_factor(25) == 0.75  # from the start by default
    with pytest.raises(ConfigError, match="penalty_anneal_updates and penalty_anneal_start must be >= 0 updates"):
        ResidualConfig(penalty_anneal_updates=100, penalty_anneal_start=-5)
    # the ladder's flags reach the cells' learners
    from tools.cli import main

    seen = _captured_ladder_configs(monkeypatch)
    flags = ["--penalty-anneal", "4000", "--penalty-anneal-start", "2000", "--output", str(tmp_path)]
    assert main(["experiment", "ladder", *flags]) == 1
    assert (seen[-1].penalty_anneal, seen[-1].penalty_anneal_start) == (4000, 2000)


def test_the_ladder_takes_the_update_to_data_ratio(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from tools.cli import main

    seen = _captured_ladder_configs(monkeypatch)
    assert main(["experiment", "ladder", "--output", str(tmp_path)]) == 1
    assert seen[-1].updates_per_step == 1
    assert main(["experiment", "ladder", "--updates-per-step", "3", "--output", str(tmp_path)]) == 1
    assert seen[-1].updates_per_step == 3
    assert main(["experiment", "ladder", "--updates-per-step", "0", "--output", str(tmp_path)]) == 2
    assert "updates_per_step must be >= 1, got 0" in capsys.readouterr().err


def test_the_ladder_refuses_fp32_with_another_precision(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """--fp32 is --precision fp32: given with --precision bf16 it contradicts it (it silently won)."""
    from tools.cli import main

    seen = _captured_ladder_configs(monkeypatch)
    argv = ["experiment", "ladder", "--output", str(tmp_path)]
    for flags in (["--fp32"], ["--fp32", "--precision", "fp32"], ["--precision", "fp32"]):
        assert main([*argv, *flags]) == 1
        assert seen[-1].bf16 is False
    n = len(seen)
    assert main([*argv, "--fp32", "--precision", "bf16"]) == 2  # a typed error, before anything runs
    assert "--fp32 is --precision fp32: give one, not --precision bf16 with it" in capsys.readouterr().err
    assert len(seen) == n


def test_a_seed_without_its_prior_is_prepared_again_and_checked(tmp_path: Path) -> None:
    """A committed results folder keeps seed<k>/prepared.json but not the prior or the demonstrations: adding a
    method to it prepares the seed again, and refuses if that does not record the same demonstrations."""
    from tools.experiment import prepare_seed

    cfg = quick(LadderConfig(task="pick_cube"))
    sdir = tmp_path / "seed0"
    first = prepare_seed(cfg, 0, str(tmp_path))
    (sdir / "prior.pt").unlink()
    shutil.rmtree(sdir / "demos")
    again = prepare_seed(cfg, 0, str(tmp_path))
    assert (sdir / "prior.pt").is_file() and list((sdir / "demos").glob("*.mcap"))
    assert {k: again[k] for k in first} == first  # the recorded preparation is kept, the new prior loss beside it
    assert again["reprepared_prior_final_loss"] == pytest.approx(first["prior_final_loss"], rel=1e-4)
    # a preparation on record that these demonstrations do not reproduce: refused, the seed left unprepared
    tampered = {**first, "demo_transitions": first["demo_transitions"] + 1}
    (sdir / "prepared.json").write_text(json.dumps(tampered))
    (sdir / "prior.pt").unlink()
    with pytest.raises(ConfigError, match="did not reproduce its prepared.json.*demo_transitions: recorded") as err:
        prepare_seed(cfg, 0, str(tmp_path))
    assert "the demonstrations are the recorded ones" not in str(err.value)
    assert not (sdir / "prior.pt").exists()
    # the same demonstrations, but a prior that fit otherwise (another CPU): refused too
    (sdir / "prepared.json").write_text(json.dumps({**first, "prior_final_loss": 1.01 * first["prior_final_loss"]}))
    with pytest.raises(ConfigError, match="prior_final_loss: recorded.*the demonstrations are the recorded ones"):
        prepare_seed(cfg, 0, str(tmp_path))
    assert not (sdir / "prior.pt").exists() and not (sdir / "demos").exists()
    # the same counts, but other demonstrations (the expert or the simulator changed since): their basis differs
    # from the recorded one, which is left as it was, and the prior is not fit
    from learning.synergy import SynergyBasis

    (sdir / "prepared.json").write_text(json.dumps(first))
    basis = SynergyBasis.load(sdir / "synergy.npz")
    other = SynergyBasis(basis.components, basis.mean + 1e-3, basis.explained_variance, basis.explained_ratio)
    other.save(sdir / "synergy.npz")
    recorded = (sdir / "synergy.npz").read_bytes()
    with pytest.raises(ConfigError, match=r"other demonstrations than its synergy.npz.*mean: max \|difference\| 0.001"):
        prepare_seed(cfg, 0, str(tmp_path))
    assert (sdir / "synergy.npz").read_bytes() == recorded
    assert not (sdir / "prior.pt").exists() and not (sdir / "demos").exists()


def test_the_squeeze_refuses_an_image_ladder(tmp_path: Path) -> None:
    """The squeeze runs the prior on observations alone (and reads the object's place from the task state): on a
    ladder whose policies see cameras it refuses, naming them, before any work (the other controls take it:
    `test_images`)."""
    from tools.squeeze import squeeze

    cfg = LadderConfig(task="pick_cube", cameras=("wrist", "front"), task_state=False)
    (tmp_path / "config.json").write_text(json.dumps(dataclasses.asdict(cfg)))
    said = r"`whirl experiment squeeze` is for ladders whose policies see the state alone; this one's also see "
    with pytest.raises(ConfigError, match=said + r"the cameras \['wrist', 'front'\]"):
        squeeze(tmp_path)


def test_a_control_refuses_a_seed_whose_demonstrations_are_damaged(tmp_path: Path) -> None:
    """diagnose, placebo and the others read the states the cells trained on: a truncated demonstrations file
    is an error naming it (training takes such a file's readable part and warns)."""
    from retarget.errors import InvalidInputError
    from teleop.episode import Outcome
    from teleop.mux import Mode, Transition
    from teleop.record.recorder import SessionMetadata, SessionRecorder
    from tools.experiment import seed_demonstrations

    sdir = tmp_path / "seed0"
    path = sdir / "demos" / "demo.mcap"
    path.parent.mkdir(parents=True)
    with SessionRecorder(path, SessionMetadata(task="pick_cube", robot="sim")) as rec:
        rec.episode_begin(0.0, 0, "pick_cube")
        for k in range(200):
            z = np.full(22, 0.01 * k)
            rec.transition(Transition(0.05 * k, np.zeros(36), z, z, z, 1, Mode.HUMAN, False, episode=0, step=k))
        rec.episode_end(10.0, 0, Outcome.SUCCESS, 200)
    assert len(seed_demonstrations(sdir)) == 199
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InvalidInputError, match=r"seed0's demonstrations are truncated or damaged: \[.*demo\.mcap"):
        seed_demonstrations(sdir)
