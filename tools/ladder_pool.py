"""Several ladder folders pooled into one paired test of two methods (by default WHIRL against Residual RL).

Each (folder, seed) where both methods were trained is one unit: one seed's demonstrations, prior and evaluation
placements, met by both methods. Over all units:
- success: the discordant evaluation rollouts summed over the units (A succeeded where B failed, and the reverse,
  on the same placement), with the one-sided exact McNemar p that A succeeds more often, and that B does;
- takeovers: each unit's final rho_k (the last step-weighted rolling-5 intervention fraction of training,
  `sec:exp-metrics`) for A and B; the units where A ends lower, higher and level; the one-sided Wilcoxon
  signed-rank p that A ends lower (level units dropped) and the sign test's; the mean over units of each; the
  operator's share of all training steps of each. (The sign test is free of each task's scale of takeovers; the
  Wilcoxon test ranks the differences of all tasks together, so a task with many takeovers weighs more.)
A (task, seed) may come from one folder only: two folders with the same task and seed share that seed's
demonstrations and prior (the ladder draws both from the seed), so they are not independent draws.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from learning.config import METHODS
from learning.metrics import mcnemar_one_sided
from retarget.errors import ConfigError
from tools.experiment import require_ladder_folder
from tools.ladder_report import final_rho_k, load_cells, paired_comparison


@dataclasses.dataclass(frozen=True)
class Unit:
    """One seed of one ladder folder, met by methods A and B."""

    folder: str
    task: str
    seed: int
    successes_a: int
    successes_b: int
    episodes: int  # evaluation rollouts paired between A and B
    only_a: int  # A succeeded, B failed, same placement
    only_b: int
    placements: str  # "matched" | "not recorded" (paired by index) | "MISMATCHED"
    final_rho_a: float | None  # None: the method does not train (bc) or has no training episodes
    final_rho_b: float | None
    human_steps_a: int  # operator-driven training steps
    steps_a: int  # all training steps
    human_steps_b: int
    steps_b: int


def _steps(cell: dict[str, Any]) -> tuple[int, int]:
    eps = cell.get("train_episodes") or []
    return sum(int(e["human_steps"]) for e in eps), sum(int(e["steps"]) for e in eps)


def pool_units(folders: Sequence[str | Path], a: str = "whirl", b: str = "residual_rl") -> list[Unit]:
    """The units of `folders` (see the module's docstring); raises ConfigError for a folder that is not a ladder's,
    one where A and B never share a seed, a method that does not exist, or a (task, seed) in two folders."""
    if a not in METHODS or b not in METHODS or a == b:
        raise ConfigError(f"two different methods are needed, from {', '.join(METHODS)}; got {a!r} and {b!r}")
    if not folders:
        raise ConfigError("no ladder folder given")
    units: list[Unit] = []
    seen: dict[tuple[str, int], str] = {}
    for folder in folders:
        out = Path(folder)
        require_ladder_folder(out)
        task = str(json.loads((out / "config.json").read_text())["task"])
        cells = load_cells(out)
        common = sorted(set(cells.get(a, {})) & set(cells.get(b, {})))
        if not common:
            have = ", ".join(f"{m} (seeds {sorted(s)})" for m, s in sorted(cells.items())) or "no cells"
            raise ConfigError(f"{out}: no seed has both {a} and {b}; it has {have}")
        for seed in common:
            if (task, seed) in seen:
                raise ConfigError(
                    f"{task} seed {seed} is in both {seen[task, seed]} and {out}: the two share that seed's "
                    "demonstrations and prior, so they are not independent; pass one of them"
                )
            seen[task, seed] = str(out)
            ca, cb = cells[a][seed], cells[b][seed]
            pair = paired_comparison({a: {seed: ca}, b: {seed: cb}}, a, b)
            ha, ta = _steps(ca)
            hb, tb = _steps(cb)
            units.append(Unit(
                folder=str(out), task=task, seed=seed,
                successes_a=int(ca["eval"]["successes"]), successes_b=int(cb["eval"]["successes"]),
                episodes=pair["only_a"] + pair["only_b"] + pair["both"] + pair["neither"],
                only_a=pair["only_a"], only_b=pair["only_b"], placements=pair["placements"],
                final_rho_a=final_rho_k({seed: ca}).get(seed), final_rho_b=final_rho_k({seed: cb}).get(seed),
                human_steps_a=ha, steps_a=ta, human_steps_b=hb, steps_b=tb,
            ))  # fmt: skip
    return units


def pooled_test(units: Sequence[Unit]) -> dict[str, Any]:
    """The pooled success and takeover comparison of `units` (A against B)."""
    only_a = sum(u.only_a for u in units)
    only_b = sum(u.only_b for u in units)
    result: dict[str, Any] = {
        "units": len(units),
        "episodes": sum(u.episodes for u in units),
        "successes_a": sum(u.successes_a for u in units),
        "successes_b": sum(u.successes_b for u in units),
        "only_a": only_a,
        "only_b": only_b,
        "mcnemar_one_sided": mcnemar_one_sided(only_a, only_b),  # A succeeds more often
        "mcnemar_one_sided_b": mcnemar_one_sided(only_b, only_a),  # B does
        "placements": sorted({u.placements for u in units}),
        "takeovers": None,
    }
    rho = [(u.final_rho_a, u.final_rho_b) for u in units if u.final_rho_a is not None and u.final_rho_b is not None]
    if not rho:
        return result
    ra = np.array([x for x, _ in rho])
    rb = np.array([y for _, y in rho])
    d = ra - rb
    lower, higher = int(np.sum(d < 0)), int(np.sum(d > 0))
    nonzero = d[d != 0]
    wilcoxon = float(stats.wilcoxon(nonzero, zero_method="wilcox", alternative="less").pvalue) if nonzero.size else None
    ha, ta = sum(u.human_steps_a for u in units), sum(u.steps_a for u in units)
    hb, tb = sum(u.human_steps_b for u in units), sum(u.steps_b for u in units)
    result["takeovers"] = {
        "units": len(rho),
        "a_lower": lower,
        "a_higher": higher,
        "level": len(rho) - lower - higher,
        "final_rho_mean_a": float(ra.mean()),
        "final_rho_mean_b": float(rb.mean()),
        "ratio_of_means": float(ra.mean() / rb.mean()) if rb.mean() > 0 else None,
        "wilcoxon_one_sided": wilcoxon,  # A's final rho_k lower
        "sign_test_one_sided": mcnemar_one_sided(lower, higher),
        "operator_share_a": ha / ta if ta else None,
        "operator_share_b": hb / tb if tb else None,
    }
    return result


def ladder_pool(folders: Sequence[str | Path], a: str = "whirl", b: str = "residual_rl") -> dict[str, Any]:
    """`pool_units` and `pooled_test`, overall and per task."""
    units = pool_units(folders, a, b)
    tasks = sorted({u.task for u in units})
    return {
        "a": a,
        "b": b,
        "folders": [str(f) for f in folders],
        "pooled": pooled_test(units),
        "per_task": {t: pooled_test([u for u in units if u.task == t]) for t in tasks},
        "units": [dataclasses.asdict(u) for u in units],
    }


def _p(x: float | None) -> str:
    return "-" if x is None else f"{x:.3g}"


def pool_lines(result: dict[str, Any]) -> list[str]:
    """The printed summary of `ladder_pool`'s result."""
    a, b = result["a"], result["b"]
    lines = []
    for name, r in [("all", result["pooled"]), *result["per_task"].items()]:
        line = (
            f"{name}: {r['units']} seeds, {r['episodes']} paired rollouts; successes {a} {r['successes_a']}, "
            f"{b} {r['successes_b']}; {a} only {r['only_a']}, {b} only {r['only_b']} (one-sided McNemar p, {a} "
            f"better {_p(r['mcnemar_one_sided'])}, {b} better {_p(r['mcnemar_one_sided_b'])})"
        )
        if (t := r["takeovers"]) is not None:
            line += (
                f"; final rho_k mean {t['final_rho_mean_a']:.3f} vs {t['final_rho_mean_b']:.3f}, {a} lower on "
                f"{t['a_lower']}, higher on {t['a_higher']}, level on {t['level']} (one-sided Wilcoxon p "
                f"{_p(t['wilcoxon_one_sided'])}, sign test p {_p(t['sign_test_one_sided'])})"
            )
        if r["placements"] != ["matched"]:
            line += f"; placements {', '.join(r['placements'])}"
        lines.append(line)
    return lines
