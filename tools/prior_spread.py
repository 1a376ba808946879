"""`whirl experiment prior-spread --output DIR [--fits 6]`: how much of a seed's prior success is the fit's luck?

For each prepared seed of a ladder (DIR/seed*/prepared.json), the behaviour prior is fitted again on that seed's
demonstrations, with the ladder's prior steps, for fit seeds 0 .. fits-1 (the ladder's own prior is fit seed =
the seed), and each fit is evaluated exactly as the ladder evaluates `bc`: the same rollouts (seeds
20000 + 100 seed), pedal disabled. Only the fit's randomness (initialisation, minibatch order) differs between
the rows of a seed: same demonstrations, synergy basis, steps and evaluation.

Written to DIR/prior_spread.json ({seed: [{fit_seed, final_loss, successes, episodes, failure_stages}]}, the
last as in the ladder report: where the failed rollouts stopped, `teleop.sim.stage`); one line per seed on
stdout with the successes of each fit.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from retarget.errors import ConfigError
from tools.result_files import malformed, read_record
from tools.worker_pool import init_worker, worker_pool


def fit_and_evaluate(out: str, seed: int, fit_seed: int) -> dict[str, Any]:
    """Refit seed `seed`'s prior with `fit_seed` and evaluate it as the ladder's bc cell."""
    import torch

    from learning.agent import WhirlAgent
    from learning.config import LearnerConfig, method_config
    from learning.prior import fit_prior
    from learning.synergy import SynergyBasis
    from tools.experiment import _evaluate, load_ladder_config, seed_demonstrations

    init_worker()
    cfg, sdir = load_ladder_config(out), Path(out) / f"seed{seed}"
    demos = seed_demonstrations(sdir)
    torch.manual_seed(fit_seed)  # (as the ladder's preparation does, with fit seed = seed)
    prior, losses = fit_prior(demos, cfg.prior_config(LearnerConfig().prior), fit_seed, cfg.images(demos))
    agent = WhirlAgent(method_config("bc"), demos.obs.shape[1], SynergyBasis.load(sdir / "synergy.npz"), prior)
    ev, _, wall = _evaluate(cfg, seed, "bc", agent)
    s = ev["summary"]
    from teleop.sim.stage import count_failure_stages

    return {
        "failure_stages": count_failure_stages(ev["episodes"]),
        "fit_seed": fit_seed,
        "final_loss": losses[-1] if losses else float("nan"),
        "successes": int(s["successes"]),
        "episodes": int(s["episodes"]),
        "eval_wall_s": wall,
    }


def _read_done(path: Path) -> dict[tuple[int, int], dict[str, Any]]:
    """The fits an earlier run measured: {(seed, fit_seed): row}; none if the file is missing."""
    redo = "delete it to fit the priors afresh (`whirl experiment prior-spread`), or restore it"
    raw = read_record(path, redo)
    try:
        return {} if raw is None else {(int(s), int(r["fit_seed"])): r for s, rows in raw.items() for r in rows}
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise malformed(path, exc, redo) from None


def prior_spread(output: str | Path, fits: int = 6, jobs: int = 2) -> dict[str, list[dict[str, Any]]]:
    """Fit seeds 0 .. fits-1 for every prepared seed (those already in DIR/prior_spread.json are kept)."""
    out = Path(output)
    if fits < 1 or jobs < 1:
        raise ConfigError(f"fits and jobs must be >= 1, got fits={fits}, jobs={jobs}")
    from tools.experiment import require_ladder_folder

    require_ladder_folder(out)
    seeds = sorted(int(p.parent.name[4:]) for p in out.glob("seed*/prepared.json"))
    if not seeds:
        raise ConfigError(f"{out} has no prepared seeds (seed*/prepared.json): run `whirl experiment ladder`")
    done = _read_done(out / "prior_spread.json")  # (fits measured before are kept, not refitted)
    todo = [(s, k) for s in seeds for k in range(fits) if (s, k) not in done]
    if jobs == 1 or len(todo) <= 1:
        rows = [fit_and_evaluate(str(out), s, k) for s, k in todo]
    else:
        with worker_pool(jobs) as pool:
            rows = list(pool.map(fit_and_evaluate, [str(out)] * len(todo), *zip(*todo, strict=True)))
    done |= dict(zip(todo, rows, strict=True))
    result: dict[str, list[dict[str, Any]]] = {}
    for (seed, _), row in sorted(done.items()):
        result.setdefault(str(seed), []).append(row)
    for s, rs in result.items():
        wins = ", ".join(f"{r['successes']}" for r in rs)
        total = sum(r["successes"] for r in rs)
        n = sum(r["episodes"] for r in rs)
        print(f"seed {s}: prior successes per fit seed 0..{len(rs) - 1}: {wins} of {rs[0]['episodes']} ({total}/{n})")
    from learning.checkpoint import write_text_atomic

    write_text_atomic(out / "prior_spread.json", json.dumps(result, indent=1))
    return result
