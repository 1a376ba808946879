"""`whirl experiment placebo`: the prior plus a random residual of the trained residuals' size.

A control for the ladder. Each seed's prior is evaluated as the ladder evaluates a cell (same rollouts, pedal
disabled, deterministic policy) with a residual that learned nothing: a freshly initialised encoder and actor
(init seed = the draw), the actor's mean outputs scaled so that, on the seed's demonstration states, the residual
uses as much of its range as the ladder's trained residuals did in their evaluation (the mean over the trained
cells of `residual_usage` arm_mean and synergy_mean, unless given). It is a smooth function of the state like a
learned residual, only not learned. How far its successes spread over draws is the evaluation's sensitivity to
a perturbation of that size; a trained cell inside that spread is not told apart from one that learned nothing.
On an image ladder the encoder's camera trunks are drawn afresh too, and the demonstration states carry their
recorded frames (`tools.demo_states`).
Written to DIR/placebo.json (draws already there are kept); the ladder report shows it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from retarget.errors import ConfigError
from tools.result_files import malformed, read_record
from tools.worker_pool import init_worker, worker_pool


def trained_usage(out: Path) -> tuple[float, float]:
    """(arm, synergy): the mean `residual_usage` of the ladder's trained cells (fractions of full scale)."""
    arm, syn = [], []
    for p in sorted(out.glob("cells/*_seed*.json")):
        if p.stem.startswith("bc_"):
            continue
        u = json.loads(p.read_text()).get("residual_usage") or {}
        if u.get("steps"):
            arm.append(u["arm_mean"])
            syn.append(u["synergy_mean"])
    if not arm:
        raise ConfigError(f"{out}/cells has no trained cell with a measured residual use: give --arm and --synergy")
    return float(np.mean(arm)), float(np.mean(syn))


def _scale_for(mu: np.ndarray, target: float) -> float:
    """c with mean |tanh(c mu)| = target (bisection: the mean grows with c, toward the share of nonzero mu)."""
    lo, hi = 0.0, 1.0
    while np.mean(np.abs(np.tanh(hi * mu))) < target:
        hi *= 2.0
        if hi > 1e9:
            raise ConfigError(f"no scale of the random residual reaches a use of {target} on these states")
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.mean(np.abs(np.tanh(mid * mu))) < target else (lo, mid)
    return 0.5 * (lo + hi)


def placebo_agent(out: str, seed: int, draw: int, arm_use: float, synergy_use: float) -> tuple[Any, dict[str, float]]:
    """The seed's prior with a random residual (init seed 1000 + draw) scaled to the given use on the seed's
    demonstration states; -> (agent, {"arm_scale_factor", "synergy_scale_factor"})."""
    import torch

    from learning.networks import ARM_DIM
    from tools.demo_states import demo_states
    from tools.experiment import _cell_agent, load_ladder_config

    cfg = load_ladder_config(out)
    agent, batch = _cell_agent(cfg, seed, "resfit", out)
    torch.manual_seed(1000 + draw)
    for m in [*agent.encoder.modules(), *agent.actor.net]:
        if isinstance(m, torch.nn.Linear | torch.nn.Conv2d):
            m.reset_parameters()
    if (img := agent.encoder.images) is not None:  # (its cameras' linear maps are parameters, drawn as at start)
        bound = 1.0 / img.flat**0.5
        with torch.no_grad():
            img.proj_w.uniform_(-bound, bound)
            img.proj_b.uniform_(-bound, bound)
    demos = demo_states(batch, agent)
    last = agent.actor.net[-1]
    z = demos.encode(agent)
    with torch.no_grad():
        mu = agent.actor.net(torch.cat([z, agent.bc_norm(torch.as_tensor(demos.a_bc, dtype=torch.float32))], -1))
        mu = mu[:, : last.out_features // 2].double().numpy()  # (N, 6 + K): the means; the rest are log-stds
        c_arm = _scale_for(mu[:, :ARM_DIM], arm_use)
        c_syn = _scale_for(mu[:, ARM_DIM:], synergy_use)
        for rows, c in ((slice(0, ARM_DIM), c_arm), (slice(ARM_DIM, last.out_features // 2), c_syn)):
            last.weight[rows] *= c
            last.bias[rows] *= c
    return agent, {"arm_scale_factor": c_arm, "synergy_scale_factor": c_syn}


def evaluate_placebo(out: str, seed: int, draw: int, arm_use: float, synergy_use: float) -> dict[str, Any]:
    from teleop.sim.stage import count_failure_stages
    from tools.experiment import _evaluate, load_ladder_config

    init_worker()
    agent, factors = placebo_agent(out, seed, draw, arm_use, synergy_use)
    ev, usage, wall = _evaluate(load_ladder_config(out), seed, "placebo", agent)
    eps = ev["episodes"]
    print(f"placebo seed {seed} draw {draw}: {ev['summary']['successes']}/{len(eps)} ({wall:.0f} s)", flush=True)
    return {
        "seed": seed, "draw": draw, "target_use": {"arm": arm_use, "synergy": synergy_use}, **factors,
        "successes": ev["summary"]["successes"], "episodes": len(eps),
        "physics_faults": ev["summary"]["physics_faults"],
        "outcomes": [e["outcome"] for e in eps], "failure_stages": count_failure_stages(eps),
        "residual_usage": usage, "wall_s": wall,
    }  # fmt: skip


def _read_done(path: Path) -> dict[tuple[int, int], dict[str, Any]]:
    redo = "delete it to measure the placebo draws afresh (`whirl experiment placebo`), or restore it"
    raw = read_record(path, redo)
    try:
        return {} if raw is None else {(int(r["seed"]), int(r["draw"])): r for r in raw["draws"]}
    except (KeyError, TypeError, ValueError) as exc:
        raise malformed(path, exc, redo) from None


def placebo(
    output: str | Path, draws: int = 3, jobs: int = 2, arm: float | None = None, synergy: float | None = None
) -> dict[str, Any]:
    """Draws 0 .. draws-1 of the placebo residual for every prepared seed."""
    out = Path(output)
    if draws < 1 or jobs < 1:
        raise ConfigError(f"draws and jobs must be >= 1, got draws={draws}, jobs={jobs}")
    from tools.experiment import load_ladder_config

    load_ladder_config(out)  # (a ConfigError where out holds no ladder)
    seeds = sorted(int(p.parent.name[4:]) for p in out.glob("seed*/prior.pt"))
    if not seeds:
        raise ConfigError(f"{out} has no prepared seeds with a prior (seed*/prior.pt): run `whirl experiment ladder`")
    done = _read_done(out / "placebo.json")
    # Every draw of one placebo.json shares one target use: draws added later (a seed added to the ladder) are
    # scaled as the first ones were, not to the use of a cell set that has grown since.
    held = {tuple(sorted(r["target_use"].items())) for r in done.values() if r.get("target_use")}
    if len(held) > 1:
        raise ConfigError(f"{out}/placebo.json holds draws at more than one target use: {sorted(held)}")
    stored = dict(held.pop()) if held else None
    if stored is not None and arm is None and synergy is None:
        arm, synergy = stored["arm"], stored["synergy"]
    measured = trained_usage(out) if arm is None or synergy is None else (arm, synergy)
    arm_use, syn_use = arm if arm is not None else measured[0], synergy if synergy is not None else measured[1]
    for name, v in (("arm", arm_use), ("synergy", syn_use)):
        if not 0.0 < v < 1.0:
            raise ConfigError(f"the {name} residual use must be in (0, 1) of full scale, got {v}")
    if stored is not None and (arm_use, syn_use) != (stored["arm"], stored["synergy"]):
        raise ConfigError(
            f"{out}/placebo.json holds draws at arm {stored['arm']:.4g}, synergy {stored['synergy']:.4g} of full "
            f"scale; add draws at the same use (leave out --arm and --synergy) or move placebo.json away"
        )
    todo = [(s, d) for s in seeds for d in range(draws) if (s, d) not in done]
    n = len(todo)
    seeds_todo, draws_todo = [s for s, _ in todo], [d for _, d in todo]
    if jobs == 1 or n <= 1:
        rows = [evaluate_placebo(str(out), s, d, arm_use, syn_use) for s, d in todo]
    else:
        with worker_pool(jobs) as pool:
            outs, arms, syns = [str(out)] * n, [arm_use] * n, [syn_use] * n
            rows = list(pool.map(evaluate_placebo, outs, seeds_todo, draws_todo, arms, syns))
    done |= {(r["seed"], r["draw"]): r for r in rows}
    result = {"draws": [done[k] for k in sorted(done)]}
    from learning.checkpoint import write_text_atomic

    write_text_atomic(out / "placebo.json", json.dumps(result, indent=1))
    return result


def placebo_table(out: Path) -> list[dict[str, Any]]:
    """Per seed: the placebo draws' successes (draw order) and their episodes; [] when placebo.json is absent."""
    done = _read_done(out / "placebo.json")
    rows = []
    for s in sorted({k[0] for k in done}):
        draws = [done[k] for k in sorted(done) if k[0] == s]
        rows.append({
            "seed": s, "successes": [d["successes"] for d in draws], "episodes": draws[0]["episodes"],
            "arm_use": float(np.mean([d["residual_usage"].get("arm_mean", 0.0) for d in draws])),
            "synergy_use": float(np.mean([d["residual_usage"].get("synergy_mean", 0.0) for d in draws])),
        })  # fmt: skip
    return rows
