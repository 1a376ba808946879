"""`whirl experiment residual-parts`: which part of a trained residual helps or hurts.

Each trained cell of a ladder (`DIR/cells/<method>_seed<s>.pt`) is evaluated again as the ladder evaluates it
(same rollouts, pedal disabled, deterministic), once with only its arm residual (the hand at the prior's
targets) and once with only its hand residual (the arm at the prior's targets). With the cell's own evaluation
(both parts) and the seed's bc cell (neither) that gives each cell's four corners on the same placements.
Written to DIR/residual_parts.json (cells already there are kept); the ladder report shows it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from retarget.errors import ConfigError
from tools.result_files import malformed, read_record
from tools.worker_pool import init_worker, worker_pool

#: The single parts evaluated: (name, the residual parts kept).
PART_VARIANTS = (("arm_only", ("arm",)), ("hand_only", ("hand",)))


def evaluate_parts(out: str, method: str, seed: int, variant: str) -> dict[str, Any]:
    from teleop.sim.stage import count_failure_stages
    from tools.experiment import _evaluate, trained_cell_agent

    init_worker()
    cfg, agent, _ = trained_cell_agent(out, seed, method)
    ev, usage, wall = _evaluate(cfg, seed, method, agent, parts=dict(PART_VARIANTS)[variant])
    eps = ev["episodes"]
    print(f"{method} seed {seed} {variant}: {ev['summary']['successes']}/{len(eps)} ({wall:.0f} s)", flush=True)
    return {
        "method": method, "seed": seed, "variant": variant,
        "successes": ev["summary"]["successes"], "episodes": len(eps),
        "physics_faults": ev["summary"]["physics_faults"],
        "outcomes": [e["outcome"] for e in eps], "failure_stages": count_failure_stages(eps),
        "residual_usage": usage, "wall_s": wall,
    }  # fmt: skip


def _read_done(path: Path) -> dict[tuple[str, int, str], dict[str, Any]]:
    redo = "delete it to evaluate the residual's parts afresh (`whirl experiment residual-parts`), or restore it"
    raw = read_record(path, redo)
    try:
        return {} if raw is None else {(r["method"], int(r["seed"]), r["variant"]): r for r in raw["cells"]}
    except (KeyError, TypeError, ValueError) as exc:
        raise malformed(path, exc, redo) from None


def residual_parts(output: str | Path, methods: tuple[str, ...] = (), jobs: int = 2) -> dict[str, Any]:
    """Evaluate every trained cell of `methods` (all trained methods when empty) with one residual part only."""
    out = Path(output)
    if jobs < 1:
        raise ConfigError(f"jobs must be >= 1, got {jobs}")
    from tools.experiment import require_ladder_folder

    require_ladder_folder(out)
    cells = sorted(out.glob("cells/*_seed*.pt"))
    found = [(p.stem.rsplit("_seed", 1)[0], int(p.stem.rsplit("_seed", 1)[1])) for p in cells]
    if methods:
        unknown = sorted(set(methods) - {m for m, _ in found})
        if unknown:
            have = sorted({m for m, _ in found})
            raise ConfigError(f"no trained cells of {unknown} in {out}/cells; trained methods there: {have}")
        found = [(m, s) for m, s in found if m in methods]
    if not found:
        raise ConfigError(f"{out}/cells has no trained agents (*.pt): run `whirl experiment ladder` first")
    done = _read_done(out / "residual_parts.json")
    todo = [(m, s, v) for m, s in found for v, _ in PART_VARIANTS if (m, s, v) not in done]
    if jobs == 1 or len(todo) <= 1:
        rows = [evaluate_parts(str(out), *t) for t in todo]
    else:
        with worker_pool(jobs) as pool:
            rows = list(pool.map(evaluate_parts, [str(out)] * len(todo), *zip(*todo, strict=True)))
    done |= {(r["method"], r["seed"], r["variant"]): r for r in rows}
    result = {"cells": [done[k] for k in sorted(done)]}
    from learning.checkpoint import write_text_atomic

    write_text_atomic(out / "residual_parts.json", json.dumps(result, indent=1))
    return result


def parts_table(out: Path, cells: dict[str, dict[int, dict[str, Any]]]) -> list[dict[str, Any]]:
    """Per method: successes pooled over the seeds evaluated with single parts, for none (the seed's bc cell),
    arm only, hand only and both (the cell's own evaluation); [] when residual_parts.json is absent."""
    done = _read_done(out / "residual_parts.json")
    table = []
    for m in sorted({k[0] for k in done}):
        seeds = sorted(s for s in {k[1] for k in done if k[0] == m} if all((m, s, v) in done for v, _ in PART_VARIANTS))
        if not seeds or m not in cells or "bc" not in cells:
            continue
        row: dict[str, Any] = {"method": m, "seeds": seeds}
        row["none"] = [cells["bc"][s]["eval"]["successes"] for s in seeds if s in cells["bc"]]
        for v, _ in PART_VARIANTS:
            row[v] = [done[(m, s, v)]["successes"] for s in seeds]
        row["both"] = [cells[m][s]["eval"]["successes"] for s in seeds]
        row["episodes"] = sum(done[(m, s, PART_VARIANTS[0][0])]["episodes"] for s in seeds)
        table.append(row)
    return table
