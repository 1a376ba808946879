"""The ladder experiment's report from its cell files: `report.json`, `report.md` and the figures.

- Success table (`tab:main` style): per method, successes / N pooled over seeds, rate, Wilson 95% interval,
  per-seed counts, and the one-sided Fisher exact p of whirl vs residual_rl (pooled; also per seed).
- `rho_k.png` (`fig:main` style): the step-weighted rolling-5 intervention fraction over training episodes,
  mean over seeds with the min-max band, residual_rl vs whirl.
- `raw_traces.png` (`fig:raw-traces`): per-episode u_i / T_i.
- `ablation.png` (`fig:ablation`): whirl, whirl_ai0, residual_rl (when the ablation ran).
- The exact command, versions and machine that produced it.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import subprocess
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from learning.metrics import (
    fisher_one_sided,
    intervention_fraction,
    mcnemar_one_sided,
    rolling_intervention_fraction,
    wilson_interval,
)
from retarget.errors import ConfigError
from tools.intervention_head import head_lines, head_table
from tools.ladder_diagnose import diagnose_table
from tools.placebo import placebo_table
from tools.residual_parts import parts_table
from tools.result_files import CELL_KEYS, read_record
from tools.squeeze import squeeze_table

COLORS = {"whirl": "#1f5fbf", "residual_rl": "#c0392b", "whirl_ai0": "#7d3c98", "resfit": "#7f8c8d", "bc": "#2c3e50"}
LABELS = {
    "bc": "Behaviour prior (BC)",
    "resfit": "ResFiT",
    "residual_rl": "Residual RL (WHIRL w/o WM)",
    "whirl": "WHIRL",
    "whirl_ai0": "WHIRL (alpha_i = 0)",
}


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "machine": platform.machine(), "platform": platform.platform()}
    from importlib.metadata import PackageNotFoundError, version

    from learning.precision import cpu_capability, cpu_model, native_bf16

    # (the cells' numbers depend on the CPU: fp32 / bf16 rounding and the matmul kernels it selects)
    out |= {"cpu": cpu_model(), "cpu_capability": cpu_capability(), "hardware_bf16": str(native_bf16())}

    for dist in ("numpy", "torch", "mujoco", "mink", "scipy", "matplotlib"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = "missing"
    try:
        out["git_commit"] = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, cwd=Path(__file__).parent
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain"], capture_output=True, text=True, cwd=Path(__file__).parent
        )
        out["git_dirty"] = str(bool(dirty.stdout.strip()))
    except (OSError, subprocess.CalledProcessError):
        out["git_commit"] = "unknown"
    return out


def load_cells(out: Path) -> dict[str, dict[int, dict[str, Any]]]:
    cells: dict[str, dict[int, dict[str, Any]]] = {}
    for p in sorted((out / "cells").glob("*_seed*.json")):
        try:
            r = json.loads(p.read_text())
            missing = [k for k in CELL_KEYS if k not in r]
            if missing:
                raise KeyError(", ".join(missing))
            cells.setdefault(r["method"], {})[int(r["seed"])] = r
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError(
                f"{p} is unreadable ({type(exc).__name__}): run `whirl experiment ladder` on {out} again with its "
                "flags to redo that cell (it resumes), or restore the file"
            ) from None
    return cells


def rho_traces(cells: dict[int, dict[str, Any]]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per seed: (rho_k, u_i / T_i) over the training episodes."""
    out = {}
    for seed, r in sorted(cells.items()):
        eps = r.get("train_episodes") or []
        if not eps:
            continue
        u = np.array([e["human_steps"] for e in eps], dtype=float)
        T = np.array([e["steps"] for e in eps], dtype=float)
        out[seed] = (rolling_intervention_fraction(u, T), intervention_fraction(u, T))
    return out


def final_rho_k(cells: dict[int, dict[str, Any]]) -> dict[int, float]:
    """Per seed with training episodes: the last rolling-5 rho_k of its training (the paper's final rho_k)."""
    return {seed: float(rho[-1]) for seed, (rho, _) in rho_traces(cells).items()}


def success_table(cells: dict[str, dict[int, dict[str, Any]]], methods: Sequence[str]) -> list[dict[str, Any]]:
    rows = []
    for m in methods:
        if m not in cells:
            continue
        per_seed = {s: (r["eval"]["successes"], r["eval"]["episodes"]) for s, r in sorted(cells[m].items())}
        k = sum(v[0] for v in per_seed.values())
        n = sum(v[1] for v in per_seed.values())
        lo, hi = wilson_interval(k, n) if n else (float("nan"), float("nan"))
        final_rho = list(final_rho_k(cells[m]).values())
        train_success = [
            float(np.mean([e["outcome"] == "success" for e in eps])) if (eps := r.get("train_episodes")) else None
            for r in cells[m].values()
        ]
        rows.append({
            "method": m,
            "successes": k,
            "n": n,
            "rate": k / n if n else float("nan"),
            "wilson95": [lo, hi],
            "per_seed": {str(s): f"{a}/{b}" for s, (a, b) in per_seed.items()},
            "final_rho_k_mean": float(np.mean(final_rho)) if final_rho else None,
            "final_rho_k_per_seed": final_rho,
            "train_episodes": [len(r.get("train_episodes", [])) for r in cells[m].values()],
            "train_success_rate": train_success,
            "train_wall_s": [r.get("train_wall_s", 0.0) for r in cells[m].values()],
        })  # fmt: skip
    return rows


def _band_plot(ax: Any, traces: dict[int, np.ndarray], color: str, label: str) -> None:
    if not traces:
        return
    n = min(len(t) for t in traces.values())
    if n == 0:
        return
    stack = np.stack([t[:n] for t in traces.values()])
    k = np.arange(1, n + 1)
    ax.plot(k, stack.mean(0), color=color, lw=1.8, marker="o" if n < 30 else None, ms=3,
            label=f"{label} ({len(traces)} seeds)")  # fmt: skip
    if len(traces) > 1:
        ax.fill_between(k, stack.min(0), stack.max(0), color=color, alpha=0.18, lw=0)


def _figures(out: Path, cells: dict[str, dict[int, dict[str, Any]]], task: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def rho_figure(name: str, methods: tuple[str, ...], title: str) -> str:
        fig, ax = plt.subplots(figsize=(6.0, 3.4), dpi=120)
        for m in methods:
            if m in cells:
                _band_plot(ax, {s: t[0] for s, t in rho_traces(cells[m]).items()}, COLORS[m], LABELS[m])
        ax.set_xlabel("training episode k")
        ax.set_ylabel("rolling-5 intervention fraction rho_k")
        ax.set_title(f"{task}: {title}", fontsize=9)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # (a bc-only ladder draws no trace)
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / name)
        plt.close(fig)
        return name

    made = [rho_figure("rho_k.png", ("residual_rl", "whirl"), "rho_k (lower is better), mean and min-max over seeds")]
    fig, ax = plt.subplots(figsize=(6.0, 3.4), dpi=120)
    markers = {"whirl": "o", "residual_rl": "s"}
    for m in ("residual_rl", "whirl"):
        for s, (_, raw) in rho_traces(cells.get(m, {})).items():
            ax.plot(np.arange(1, len(raw) + 1), raw, marker=markers[m], ms=2.5, lw=0.6, color=COLORS[m], alpha=0.7,
                    label=f"{LABELS[m]}" if s == min(cells[m]) else None)  # fmt: skip
    ax.set_xlabel("training episode i")
    ax.set_ylabel("u_i / T_i")
    ax.set_title(f"{task}: raw per-episode intervention fraction, every seed", fontsize=9)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "raw_traces.png")
    plt.close(fig)
    made.append("raw_traces.png")
    if "whirl_ai0" in cells:
        made.append(rho_figure("ablation.png", ("residual_rl", "whirl_ai0", "whirl"), "mechanism ablation"))
    return made


def _fmt(x: float | None, pct: bool = False) -> str:
    if x is None or not np.isfinite(x):
        return "-"
    return f"{100 * x:.0f}%" if pct else f"{x:.3f}"


def rewrite_report(out: Path) -> dict[str, Any]:
    """`whirl experiment report`: report.md/json again from the cells as they are (new sections over old runs),
    keeping the run's command, wall time and versions; `report_rewritten` names the code that rewrote it."""
    from tools.experiment import load_ladder_config

    out = Path(out)
    old_file = out / "report.json"
    if not old_file.is_file():
        raise ConfigError(f"{out} has no report.json to rewrite: run `whirl experiment ladder --output {out}`")
    try:
        old = json.loads(old_file.read_text())
        before = {(r["method"], int(s)) for r in old.get("success", []) for s in r.get("per_seed", {})}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ConfigError(
            f"{old_file} is unreadable ({type(exc).__name__}): the ladder's run record (command, wall time, versions) "
            "is lost; restore it, or run the ladder again into a new folder"
        ) from None
    have = {(m, sd) for m, by_seed in load_cells(out).items() for sd in by_seed}
    lost = sorted(before - have)
    if lost:  # (the rewritten report would have less in it than the one it replaces)
        named = ", ".join(f"{m}_seed{sd}" for m, sd in lost[:8]) + (" ..." if len(lost) > 8 else "")
        raise ConfigError(
            f"{out}/cells lacks cells the report holds ({named}): restore them, or run the ladder again to train "
            "them; the report is left as it is"
        )
    return write_report(
        out, load_ladder_config(out), old.get("wall_s"), old.get("command"),
        versions=old.get("versions"), rewritten=_versions(),
    )  # fmt: skip


def _shift_text(cfg: dict[str, Any]) -> str:
    m = float(cfg.get("object_mass_scale", 1.0))
    return "" if m == 1.0 else f"; training and evaluation with the object {m:g} times the demonstrations' mass"


def write_report(
    out: Path, cfg: Any, wall_s: float | None = None, command: list[str] | None = None,
    versions: dict[str, str] | None = None, rewritten: dict[str, str] | None = None,
) -> dict[str, Any]:  # fmt: skip
    from tools.experiment import read_invocations

    out = Path(out)
    cells = load_cells(out)
    methods = [m for m in ("bc", "resfit", "residual_rl", "whirl", "whirl_ai0") if m in cells]
    table = success_table(cells, methods)
    by = {r["method"]: r for r in table}
    fisher: dict[str, Any] = {}
    if "whirl" in by and "residual_rl" in by:
        w, b = by["whirl"], by["residual_rl"]
        fisher["pooled"] = fisher_one_sided(w["successes"], w["n"], b["successes"], b["n"])
        per = {}
        for s in sorted(set(cells["whirl"]) & set(cells["residual_rl"])):
            ew, eb = cells["whirl"][s]["eval"], cells["residual_rl"][s]["eval"]
            per[str(s)] = fisher_one_sided(ew["successes"], ew["episodes"], eb["successes"], eb["episodes"])
        fisher["per_seed"] = per
    seeds_info = []
    for p in sorted(out.glob("seed*/prepared.json")):
        seeds_info.append(read_record(p, "run the ladder again with its flags to prepare that seed anew (it resumes)"))
    spread_file = out / "prior_spread.json"  # (`whirl experiment prior-spread`, if it was run)
    spread: dict[str, Any] = read_record(spread_file, "delete it to fit the priors afresh, or restore it") or {}
    figures = _figures(out, cells, cfg.task) if cells else []
    targets = {}
    ablation = ablation_on_common_seeds(cells)
    if "whirl" in by and "residual_rl" in by:
        w, b = by["whirl"], by["residual_rl"]
        targets = {
            "whirl_success_ge_90pct": bool(w["rate"] >= 0.9),
            "whirl_beats_residual_rl_by_15pp": bool(w["rate"] - b["rate"] >= 0.15),
            # n/a when residual_rl has no interventions left: there is nothing to halve.
            "whirl_final_rho_le_half_residual_rl": (
                None
                if w["final_rho_k_mean"] is None or not b["final_rho_k_mean"]
                else bool(w["final_rho_k_mean"] <= 0.5 * b["final_rho_k_mean"])
            ),
        }
        if ablation is not None:
            rho = ablation["final_rho_k_mean"]
            if rho["residual_rl"]:
                targets["whirl_ai0_between"] = bool(rho["whirl"] <= rho["whirl_ai0"] <= rho["residual_rl"])
    report = {
        "paired": [paired_comparison(cells, a, b) for a, b in PAIRS if a in cells and b in cells],
        "residual_parts": parts_table(out, cells),  # (`whirl experiment residual-parts`, if it was run)
        "placebo": placebo_table(out),  # (`whirl experiment placebo`, if it was run)
        "squeeze": squeeze_table(out),  # (`whirl experiment squeeze`, if it was run)
        "diagnose": diagnose_table(out),  # (`whirl experiment diagnose`, if it was run)
        "intervention_head": head_table(out),  # (`whirl experiment intervention-head`, if it was run)
        "failure_stages": failure_stages(cells, methods),
        "physics_faults": physics_faults(cells),
        "pedal_check": pedal_check(cells, methods),
        "failure_phases": failure_phases(cells, methods),
        "task": cfg.task,
        "config": dataclasses.asdict(cfg),
        "command": command or sys.argv,
        "versions": versions or _versions(),
        "report_rewritten": rewritten,
        "wall_s": wall_s,
        "invocations": read_invocations(out),
        "seeds": seeds_info,
        "prior_spread": spread,
        "success": table,
        "fisher_one_sided_whirl_vs_residual_rl": fisher,
        "targets": targets,
        "ablation_common_seeds": ablation,
        "figures": figures,
        "residual_usage": {  # per method, per seed: how much of its range the residual used (the evaluation)
            m: {
                str(s): c["residual_usage"]
                for s, c in sorted(cells[m].items())
                if c.get("residual_usage", {}).get("steps")
            }
            for m in methods
            if m != "bc"
        },
    }
    (out / "report.json").write_text(json.dumps(report, indent=2))
    (out / "report.md").write_text(_markdown(report))
    return report


def ablation_on_common_seeds(cells: dict[str, dict[int, Any]]) -> dict[str, Any] | None:
    """The ablation's check (`whirl_ai0` between `whirl` and `residual_rl` in final rho_k) on the seeds all three
    trained, so that a whirl_ai0 run on fewer seeds is held against the same seeds. None where one is missing."""
    names = ("whirl", "whirl_ai0", "residual_rl")
    if any(m not in cells for m in names):
        return None
    final = {m: final_rho_k(cells[m]) for m in names}
    seeds = sorted(set.intersection(*(set(f) for f in final.values())))
    if not seeds:
        return None
    return {"seeds": seeds, "final_rho_k_mean": {m: float(np.mean([final[m][s] for s in seeds])) for m in names}}


#: The paired comparisons the report makes, (A, B): does A succeed where B fails more often than the reverse?
PAIRS = (("whirl", "residual_rl"), ("whirl", "bc"), ("residual_rl", "bc"), ("resfit", "bc"), ("whirl", "resfit"))


def paired_comparison(cells: dict[str, dict[int, Any]], a: str, b: str) -> dict[str, Any]:
    """A against B on the same evaluation rollouts, pooled over their common seeds. The ladder evaluates every
    method of a seed on the same placements (the evaluation's seed and the episode's index decide them), so
    rollout i of A and of B are a pair; where both recorded their placements (`EpisodeRecord.placement`) they
    are checked to be the same. -> the four counts, the one-sided exact McNemar p (A better) and the check:
    "matched", "not recorded" (cells from before placements were recorded: paired by index) or "MISMATCHED"."""
    only_a = only_b = both = neither = mismatched = unrecorded = 0
    for seed in sorted(set(cells[a]) & set(cells[b])):
        ea, eb = cells[a][seed].get("eval_episodes", []), cells[b][seed].get("eval_episodes", [])
        for x, y in zip(ea, eb, strict=False):
            pa, pb = x.get("placement"), y.get("placement")
            if not pa or not pb:
                unrecorded += 1
            elif len(pa) != len(pb) or not np.allclose(pa, pb, rtol=0.0, atol=1e-9):
                mismatched += 1
                continue  # not a pair
            sa, sb = x["outcome"] == "success", y["outcome"] == "success"
            only_a += sa and not sb
            only_b += sb and not sa
            both += sa and sb
            neither += not (sa or sb)
    check = "MISMATCHED" if mismatched else "not recorded" if unrecorded else "matched"
    return {
        "a": a, "b": b, "only_a": only_a, "only_b": only_b, "both": both, "neither": neither,
        "mismatched": mismatched, "placements": check, "mcnemar_one_sided": mcnemar_one_sided(only_a, only_b),
    }  # fmt: skip


def failure_phases(cells: dict[str, dict[int, Any]], methods: Sequence[str]) -> dict[str, dict[str, int]]:
    """Per method, pooled over seeds: the failed evaluation rollouts by the task's own stage at their end
    (`EpisodeRecord.phase`: long_horizon's pull | place | close), for tasks that have stages."""
    out: dict[str, dict[str, int]] = {}
    for m in methods:
        eps = (e for c in cells[m].values() for e in c.get("eval_episodes", []))
        tally = Counter(e["phase"] for e in eps if e["outcome"] != "success" and e.get("phase"))
        if tally:
            out[m] = dict(tally)
    return out


def pedal_check(cells: dict[str, dict[int, Any]], methods: Sequence[str]) -> dict[str, dict[str, dict[str, int]]]:
    """Per method and seed, training runs of human-labelled steps (takeovers as the recorded labels show them)
    against the simulated operator's presses. Runs <= presses (a press shorter than a 20 Hz step leaves no
    label; a release and a press inside one step merge two). More runs than presses: the pedal was down
    without a press (the stand-in fault fixed in e78f8f8 left it down for the rest of a run)."""
    out: dict[str, dict[str, dict[str, int]]] = {}
    for m in methods:
        for seed, c in sorted(cells[m].items()):
            presses = c.get("train", {}).get("operator_takeovers")
            if not presses:
                continue
            n_press = sum(v for k, v in presses.items() if k != "demo")
            runs = sum(int(e.get("takeovers", 0)) for e in c.get("train_episodes", []))
            if n_press == runs == 0:
                continue  # nobody at the pedal (resfit), or nothing to do
            out.setdefault(m, {})[str(seed)] = {"label_runs": runs, "operator_presses": n_press}
    return out


def failure_stages(cells: dict[str, dict[int, Any]], methods: Sequence[str]) -> dict[str, dict[str, int]]:
    """Per method, pooled over seeds: how many failed evaluation rollouts stopped at each stage
    (`teleop.sim.stage`), and how many of those lifted the object and lost it. Cells evaluated before the
    stage was recorded are left out (no rows for them)."""
    from teleop.sim.stage import count_failure_stages

    out: dict[str, dict[str, int]] = {}
    for m in methods:
        counts = count_failure_stages(e for c in cells[m].values() for e in c.get("eval_episodes", []))
        if counts is not None:
            out[m] = counts
    return out


def physics_faults(cells: dict[str, dict[int, Any]]) -> dict[str, int] | None:
    """Episodes whose physics diverged (`teleop.sim.fault`), summed over the cells' training and evaluation
    sessions; None where no cell counted them (cells written before 2026-12-18)."""
    sums, counted = {"train": 0, "eval": 0}, False
    for by_seed in cells.values():
        for c in by_seed.values():
            for part in ("train", "eval"):
                n = (c.get(part) or {}).get("physics_faults")
                if n is not None:
                    sums[part] += int(n)
                    counted = True
    return sums if counted else None


def _faults_text(faults: dict[str, int] | None) -> str:
    if faults is None:
        return "Physics faults: not counted (cells written before 2026-12-18)."
    return (
        f"Physics faults (the simulation diverged; the episode ended as `fault`): {faults['train']} training, "
        f"{faults['eval']} evaluation episodes."
    )


def _prior_targets(cfg: dict[str, Any]) -> str:
    if not cfg.get("prior_relative"):
        return "absolute arm targets"
    if not cfg.get("task_state", True):
        return "flange-relative arm targets"
    at = ", ".join(map(str, cfg["prior_objects"]))  # (resolved: `LadderConfig`, old runs via its old defaults)
    return f"flange-relative arm targets, the task-state positions at {at} seen from the flange"


def _observed_text(cfg: dict[str, Any]) -> str:
    """What the policies observe, where it is not the default state vector (robot + task state), and the episodes'
    length where it is not the task's."""
    parts = [] if cfg.get("horizon") is None else [f"training and evaluation episodes of {cfg['horizon']} steps"]
    if not cfg.get("task_state", True):
        parts.append("observations of the robot alone (no task state)")
    if cfg.get("cameras"):
        parts.append(f"the prior and the critic encoder also see the cameras {', '.join(cfg['cameras'])}")
    if cfg.get("prior_hide"):
        parts.append(f"the prior does not see {', '.join(cfg['prior_hide'])}")
    return "".join(f"; {p}" for p in parts)


def _wall_text(r: dict[str, Any]) -> str:
    """The wall time: the last call's, and with several calls on the folder (resumes), each one's and the sum."""
    calls = r.get("invocations") or []
    if len(calls) < 2:
        return f"Wall time: {(r['wall_s'] or 0) / 60:.1f} min."
    each = ", ".join(
        f"{c['wall_s'] / 60:.1f} min at {str(c.get('git_commit') or '?')[:7]}"
        + (f" ({len(c['cells'])} cells)" if c.get("cells") is not None else "")
        + (" (failed)" if c.get("error") else "")
        for c in calls
    )
    return f"Wall time: {sum(c['wall_s'] for c in calls) / 60:.1f} min over {len(calls)} invocations ({each})."


def _seeds_text(r: dict[str, Any]) -> str:
    """The seeds the folder holds (a merged or resumed folder's need not be the last call's range)."""
    cfg = r["config"]
    held = sorted(int(s["seed"]) for s in r.get("seeds") or [])
    if not held:
        return f"Seeds {cfg['seeds']} (from {cfg['first_seed']})"
    return f"Seed{'s' if len(held) > 1 else ''} {', '.join(map(str, held))}"


def _markdown(r: dict[str, Any]) -> str:
    cfg = r["config"]
    lines = [
        f"# Simulated HIL ladder: {r['task']}",
        "",
        f"Command: `{' '.join(r['command'])}`",
        "",
        f"{_seeds_text(r)}, {cfg['steps']} online transitions per cell, "
        f"{cfg['demos']} demonstrations per seed, prior {cfg['prior_steps']} steps "
        f"({_prior_targets(cfg)}), "
        f"{cfg['updates_per_step']} update(s) per transition, evaluation {cfg['eval_episodes'] or 'default'} "
        f"rollouts per cell (pedal disabled){_shift_text(cfg)}{_observed_text(cfg)}. {_wall_text(r)}",
        "",
        _faults_text(r.get("physics_faults")),
        "",
        "## Success (autonomous evaluation, pooled over seeds)",
        "",
        "| method | successes / N | rate | Wilson 95% | per seed | final rho_k (mean) | training episodes |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in r["success"]:
        lo, hi = row["wilson95"]
        lines.append(
            f"| {LABELS.get(row['method'], row['method'])} | {row['successes']}/{row['n']} | {_fmt(row['rate'], True)} "
            f"| [{_fmt(lo, True)}, {_fmt(hi, True)}] | {', '.join(row['per_seed'].values())} "
            f"| {_fmt(row['final_rho_k_mean'])} | {', '.join(map(str, row['train_episodes']))} |"
        )
    f = r["fisher_one_sided_whirl_vs_residual_rl"]
    if f:
        per = ", ".join(f"seed {s}: {p:.3f}" for s, p in f["per_seed"].items())
        lines += ["", f"One-sided Fisher exact p, WHIRL vs Residual RL: pooled {f['pooled']:.4f} ({per})."]
    paired = r.get("paired") or []
    if paired:
        lines += [
            "",
            "## Paired on the same rollouts (pooled over seeds)",
            "",
            "Every method of a seed is evaluated on the same placements, so rollout i of A and of B are a pair; "
            "the one-sided exact McNemar p asks whether A succeeds where B fails more often than the reverse.",
            "",
            "| A vs B | A only | B only | both | neither | McNemar p (A > B) | placements |",
            "|---|---|---|---|---|---|---|",
        ]
        for c in paired:
            lines.append(
                f"| {LABELS.get(c['a'], c['a'])} vs {LABELS.get(c['b'], c['b'])} | {c['only_a']} | {c['only_b']} "
                f"| {c['both']} | {c['neither']} | {c['mcnemar_one_sided']:.4f} | {c['placements']} |"
            )
    usage = r.get("residual_usage") or {}
    if any(usage.values()):
        lines += [
            "",
            "## Residual use in the evaluation (mean |residual| / full scale over steps and dimensions)",
            "",
            "| method | arm, per seed | synergies, per seed |",
            "|---|---|---|",
        ]
        for m, per_seed in usage.items():
            if per_seed:
                arm = ", ".join(f"{u['arm_mean']:.3f}" for u in per_seed.values())
                syn = ", ".join(f"{u['synergy_mean']:.3f}" for u in per_seed.values())
                lines.append(f"| {LABELS.get(m, m)} | {arm} | {syn} |")
    parts = r.get("residual_parts") or []
    if parts:
        lines += [
            "",
            "## Which part of the residual (`whirl experiment residual-parts`: successes per seed, same rollouts)",
            "",
            "| method | seeds | none (the prior) | arm only | hand only | both |",
            "|---|---|---|---|---|---|",
        ]
        for row in parts:
            keys = ("none", "arm_only", "hand_only", "both")
            cols = [", ".join(map(str, row[k])) + f" ({sum(row[k])})" for k in keys]
            seeds = ", ".join(map(str, row["seeds"]))
            lines.append(f"| {LABELS.get(row['method'], row['method'])} | {seeds} | " + " | ".join(cols) + " |")
    placebo = r.get("placebo") or []
    if placebo:
        trained = {row["method"]: row["per_seed"] for row in r["success"]}
        lines += [
            "",
            "## Placebo: the prior plus an untrained random residual of the trained ones' size "
            "(`whirl experiment placebo`)",
            "",
            "| seed | placebo successes per draw | mean | arm / synergy use | "
            + " | ".join(LABELS.get(m, m) for m in trained)
            + " |",
            "|---|---|---|---|" + "---|" * len(trained),
        ]
        for row in placebo:
            wins = row["successes"]
            cols = [trained[m].get(str(row["seed"]), "-") for m in trained]
            lines.append(
                f"| {row['seed']} | {', '.join(map(str, wins))} of {row['episodes']} | {np.mean(wins):.1f} "
                f"| {row['arm_use']:.3f} / {row['synergy_use']:.3f} | " + " | ".join(cols) + " |"
            )
        draws = min(len(row["successes"]) for row in placebo)
        pooled = [sum(row["successes"][d] for row in placebo) for d in range(draws)]
        n = sum(row["episodes"] for row in placebo)
        placebo_seeds = {str(row["seed"]) for row in placebo}

        def wins_on(row: dict[str, Any]) -> int:  # a method's successes on the placebo's seeds
            return sum(int(v.split("/")[0]) for s, v in row["per_seed"].items() if s in placebo_seeds)

        methods = "; ".join(f"{LABELS.get(row['method'], row['method'])} {wins_on(row)}" for row in r["success"])
        lines += ["", f"Pooled over those seeds, of {n}: placebo draws {', '.join(map(str, pooled))}; {methods}."]
    lines += head_lines(r.get("intervention_head") or [], LABELS)
    squeezed = r.get("squeeze") or []
    if squeezed:
        levels = sorted({lv for row in squeezed for lv in row["levels"]}, key=lambda lv: (float(lv.split()[0]), lv))
        bc: dict[str, str] = next((row["per_seed"] for row in r["success"] if row["method"] == "bc"), {})
        lines += [
            "",
            "## Squeeze: the prior plus a hand-designed hand residual (`whirl experiment squeeze`)",
            "",
            "Near the object, z_hand along the prior's own closing direction at a level of the synergy scale "
            "(1: the largest coefficient at full scale; -1: opening instead; hidden: the prior shown the hand as it "
            "would be without the squeeze). Successes per seed, same rollouts.",
            "",
            "| seed | prior | " + " | ".join(f"level {lv}" for lv in levels) + " |",
            "|---|---|" + "---|" * len(levels),
        ]
        for row in squeezed:
            cols = [f"{row['levels'][lv]}/{row['episodes']}" if lv in row["levels"] else "-" for lv in levels]
            lines.append(f"| {row['seed']} | {bc.get(str(row['seed']), '-')} | " + " | ".join(cols) + " |")
    diag = r.get("diagnose") or []
    if diag:

        def f(v: float | None, fmt: str) -> str:
            return "-" if v is None else format(v, fmt)

        lines += [
            "",
            "## The critics' pull on each residual (`whirl experiment diagnose`, on the demonstration states)",
            "",
            "balance: where the critic's median gradient meets the L2 penalty's, as a fraction of full scale; "
            "cos(demo): the arm gradient's cosine with the demonstrator's correction of the prior; cos(closing): the "
            "synergy gradient's with the prior's own closing direction, flange within 0.2 m of the object (pick "
            "tasks; > 0 asks for a firmer grip); use: the deterministic residual's mean |.| / full scale, at its "
            "initialisation -> trained.",
            "",
            "| method | seed | arm balance | cos(demo) | hand balance | cos(closing) | arm use | synergy use |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for d in diag:
            ui, ut = d.get("use_init") or {}, d.get("use_trained") or {}
            use = {p: f"{f(ui.get(p), '.3f')} -> {f(ut.get(p), '.3f')}" for p in ("arm", "synergy")}
            lines.append(
                f"| {LABELS.get(d['method'], d['method'])} | {d['seed']} | {f(d['balance_fraction'], '.1%')} | "
                f"{f(d['cos_mean'], '+.2f')} | {f(d['hand_balance_fraction'], '.1%')} | "
                f"{f(d['hand_cos_close'], '+.2f')} | {use['arm']} | {use['synergy']} |"
            )
    stages = r.get("failure_stages") or {}
    if stages:
        from teleop.sim.operator import OperatorConfig
        from teleop.sim.registry import LIFTED_M, OPENED_M
        from teleop.sim.stage import STAGES

        op = OperatorConfig()  # (the thresholds the stages are judged by, `teleop.sim.stage.StageProbe`)
        lines += [
            "",
            "## Where the failed evaluation rollouts stopped (furthest stage reached, pooled over seeds)",
            "",
            f"far: no hand link within {100 * op.miss_near_m:.0f} cm of the object; near: but never touching; "
            f"touched: but never held (>= {op.held_links} links); held: but never off its rest (pick: lifted "
            f"{100 * LIFTED_M:.1f} cm; drawer: opened {100 * OPENED_M:.0f} cm); lifted: held up, then a timeout "
            "or a drop (lost).",
            "",
            "| method | failed | " + " | ".join(STAGES) + " | lost |",
            "|---|---|" + "---|" * len(STAGES) + "---|",
        ]
        for m, c in stages.items():
            row = " | ".join(str(c[st]) for st in STAGES)
            lines.append(f"| {LABELS.get(m, m)} | {c['failed']} | {row} | {c['lost']} |")
    phases = r.get("failure_phases") or {}
    if phases:
        per = "; ".join(
            f"{LABELS.get(m, m)}: " + ", ".join(f"{k} {n}" for k, n in sorted(c.items())) for m, c in phases.items()
        )
        lines += ["", f"The failed rollouts by the task's own stage at their end: {per}."]
    pedal = r.get("pedal_check") or {}
    if pedal:
        bad = [
            f"{LABELS.get(m, m)} seed {s} ({c['label_runs']} runs, {c['operator_presses']} presses)"
            for m, per in pedal.items()
            for s, c in per.items()
            if c["label_runs"] > c["operator_presses"]
        ]
        lines += [
            "",
            "Pedal check (training takeovers in the labels against the simulated operator's presses): "
            + ("every run of labelled steps had a press." if not bad else "MORE RUNS THAN PRESSES: " + "; ".join(bad)),
        ]
    if r["targets"]:
        lines += ["", "## The issue's targets", ""]
        lines += [f"- {k}: {'met' if v else 'NOT met' if v is not None else 'n/a'}" for k, v in r["targets"].items()]
        if ab := r.get("ablation_common_seeds"):
            rho = ab["final_rho_k_mean"]
            lines.append(
                f"- (whirl_ai0_between is checked on the seeds all three trained, {', '.join(map(str, ab['seeds']))}: "
                f"final rho_k means whirl {rho['whirl']:.3f}, whirl_ai0 {rho['whirl_ai0']:.3f}, "
                f"residual_rl {rho['residual_rl']:.3f})"
            )
    if r["seeds"]:
        spread = r.get("prior_spread") or {}
        lines += ["", "## Demonstrations and prior", ""]
        lines += ["| seed | expert success | demo transitions | prior loss | prior successes, fit seeds 0.. |"]
        lines += ["|---|---|---|---|---|"]
        for s in r["seeds"]:
            fits = spread.get(str(s["seed"]), [])
            wins = ", ".join(f"{f['successes']}/{f['episodes']}" for f in fits) if fits else "-"
            lines.append(
                f"| {s['seed']} | {s['demo_successes']}/{s['demo_episodes']} | {s['demo_transitions']} "
                f"| {s['prior_final_loss']:.4f} | {wins} |"
            )
        if spread:
            lines += [
                "",
                "The last column (`whirl experiment prior-spread`): the prior fitted again on the same "
                "demonstrations with other fit seeds, each evaluated as the bc cell (fit seed = seed is the "
                "ladder's own prior).",
            ]
    lines += ["", "## Figures", ""] + [f"![{fig}]({fig})" for fig in r["figures"]]
    v = r["versions"]
    lines += ["", "## Versions", "", ", ".join(f"{k} {val}" for k, val in v.items()), ""]
    if r.get("report_rewritten"):
        w = r["report_rewritten"]
        lines += [f"This report was rewritten from the cells by `whirl experiment report` at git_commit "
                  f"{w.get('git_commit', 'unknown')} (git_dirty {w.get('git_dirty', '?')}).", ""]  # fmt: skip
    return "\n".join(lines)
