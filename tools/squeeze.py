"""`whirl experiment squeeze`: how much a hand residual within the paper's scales could give a pick task's prior.

A hand-designed residual, not a learned one: while the flange is within `near_m` of the object (both in the
observation; the scripted grasps put the flange 0.185-0.19 m from the object's origin), it adds z_hand along
the prior's own closing direction (a_bc,hand - q_open projected on the synergy basis W), at `level` of the
synergy scale (the largest coefficient), through the actor's own map hand = hand_scale tanh(W^T z / hand_scale).
The arm is the prior's. So the residual is one the actor can represent (a function of o and a_bc), and it
squeezes harder on what the prior grasps.
Each seed's prior is evaluated with it as the ladder evaluates a cell (same rollouts); level 0 is the prior.
A level that lifts the success shows the headroom a learned hand residual had and did not find; none does,
the residual's scale cannot mend the prior's failures. Written to DIR/squeeze.json (levels there are kept).

`hidden`: the prior is shown the hand as it would be without the squeeze (its observed hand joints less the
last squeeze applied; a tracking error aside), to ask whether a squeezed hand changes what the prior does next.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from retarget.errors import ConfigError
from teleop.action import HAND
from teleop.mux import PolicyOutput, Transition
from teleop.observation import FLANGE_POS, HAND_Q, ROBOT_OBS_DIM
from teleop.sink import LoopSink
from tools.result_files import malformed, read_record
from tools.worker_pool import init_worker, worker_pool

OBJECT_POS = slice(ROBOT_OBS_DIM, ROBOT_OBS_DIM + 3)  # a pick task's object position [m] (base frame)


class SqueezePolicy(LoopSink):
    """The prior plus the squeeze residual (see the module docstring); a sink like `AgentPolicy`."""

    def __init__(
        self, prior: Any, synergy: NDArray[np.float64], level: float, synergy_scale: float, hand_scale: float,
        q_open: NDArray[np.float64], near_m: float = 0.2, hidden: bool = False,
    ) -> None:  # fmt: skip
        if not -1.0 <= level <= 1.0:
            raise ConfigError(f"a squeeze level is a fraction of the synergy scale in [-1, 1], got {level}")
        self.prior, self.W = prior, np.asarray(synergy, dtype=np.float64)  # (K, 16)
        self.level, self.synergy_scale, self.hand_scale = level, synergy_scale, hand_scale
        self.q_open, self.near_m = np.asarray(q_open, dtype=np.float64), near_m
        self.hidden = hidden
        self.steps = self.squeezed = 0
        self._last = np.zeros(16)  # (16,) [rad] the hand residual of the last step

    def reset(self) -> None:
        self.prior.reset()
        self._last[:] = 0.0

    def __call__(self, obs: NDArray[np.float64]) -> PolicyOutput:
        seen = obs
        if self.hidden and self._last.any():
            seen = obs.copy()
            seen[HAND_Q] -= self._last
        a_bc = np.asarray(self.prior.act(seen), dtype=np.float64)
        a = a_bc.copy()
        self.steps += 1
        closing = a_bc[HAND] - self.q_open  # (16,) [rad]
        near = np.linalg.norm(obs[FLANGE_POS] - obs[OBJECT_POS]) < self.near_m
        if self.level and near:
            z = self.W @ closing
            z *= self.level * self.synergy_scale / max(np.abs(z).max(), 1e-12)  # (K,) [rad]
            a[HAND] += self.hand_scale * np.tanh((z @ self.W) / self.hand_scale)
            self.squeezed += 1
        self._last = a[HAND] - a_bc[HAND]
        return PolicyOutput(a, a_bc)

    def transition(self, tr: Transition) -> None:
        pass


def evaluate_squeeze(out: str, seed: int, level: float, hidden: bool = False) -> dict[str, Any]:
    from calibration.reference import REFERENCE_Q
    from learning.prior import BehaviourPrior
    from learning.residual_usage import ResidualUsage
    from learning.synergy import SynergyBasis
    from teleop.sim.stage import count_failure_stages
    from tools.experiment import load_ladder_config
    from tools.sim_session import run_sim_session

    init_worker()
    cfg, sdir = load_ladder_config(out), Path(out) / f"seed{seed}"
    from learning.config import ResidualConfig

    res = ResidualConfig()
    W = SynergyBasis.load(sdir / "synergy.npz").components
    policy = SqueezePolicy(
        BehaviourPrior.load(sdir / "prior.pt"),
        W,
        level,
        res.synergy_scale,
        res.hand_scale,
        REFERENCE_Q["open"],
        hidden=hidden,
    )
    usage = ResidualUsage(W, res.arm_scale, res.synergy_scale, res.hand_scale)
    ev = run_sim_session(
        cfg.eval_session(seed, f"squeeze {level}{' hidden' if hidden else ''}"), policy, sinks=(usage,)
    )
    eps = [dataclasses.asdict(e) for e in ev.episodes]
    tag = f"{level}{' hidden' if hidden else ''}"
    print(f"squeeze seed {seed} level {tag}: {ev.successes}/{len(eps)} ({ev.wall_s:.0f} s)", flush=True)
    return {
        "seed": seed, "level": level, "hidden": hidden, "successes": ev.successes, "episodes": len(eps),
        "physics_faults": ev.faults,
        "outcomes": [e["outcome"] for e in eps], "failure_stages": count_failure_stages(eps),
        "squeezed_share": policy.squeezed / max(1, policy.steps), "residual_usage": usage.summary(),
    }  # fmt: skip


def _rows(path: Path) -> list[dict[str, Any]]:
    """squeeze.json's rows ([] without the file); a damaged one -> ConfigError naming it."""
    redo = "delete it to measure the squeeze afresh (`whirl experiment squeeze`), or restore it"
    raw = read_record(path, redo)
    try:
        rows = [] if raw is None else list(raw["rows"])
        for r in rows:
            _key(r)
        return rows
    except (KeyError, TypeError, ValueError) as exc:
        raise malformed(path, exc, redo) from None


def _key(r: dict[str, Any]) -> tuple[int, float, bool]:
    return int(r["seed"]), float(r["level"]), bool(r.get("hidden", False))


def squeeze(
    output: str | Path, levels: tuple[float, ...] = (0.5, 1.0), jobs: int = 2, hidden: bool = False
) -> dict[str, Any]:
    out = Path(output)
    if jobs < 1 or not levels:
        raise ConfigError(f"need levels and jobs >= 1, got levels={levels}, jobs={jobs}")
    if not all(0.0 <= v <= 1.0 for v in levels):
        raise ConfigError(f"squeeze levels are shares of the synergy scale in [0, 1] (0: the prior), got {levels}")
    from teleop.sim.registry import PICK_TASKS
    from tools.experiment import load_ladder_config

    cfg = load_ladder_config(out)  # (a ConfigError where out holds no ladder)
    cfg.state_only("`whirl experiment squeeze`")
    if (task := cfg.task) not in PICK_TASKS:
        raise ConfigError(f"the squeeze is for a pick task's grasp ({PICK_TASKS}), not {task}")
    seeds = sorted(int(p.parent.name[4:]) for p in out.glob("seed*/prior.pt"))
    if not seeds:
        raise ConfigError(f"{out} has no prepared seeds with a prior (seed*/prior.pt): run `whirl experiment ladder`")
    path = out / "squeeze.json"
    done = {_key(r): r for r in _rows(path)}
    todo = [(s, float(v)) for s in seeds for v in levels if (s, float(v), hidden) not in done]
    if jobs == 1 or len(todo) <= 1:
        rows = [evaluate_squeeze(str(out), s, v, hidden) for s, v in todo]
    else:
        with worker_pool(jobs) as pool:
            n = len(todo)
            rows = list(pool.map(evaluate_squeeze, [str(out)] * n, *zip(*todo, strict=True), [hidden] * n))
    done |= {_key(r): r for r in rows}
    result = {"rows": [done[k] for k in sorted(done)]}
    from learning.checkpoint import write_text_atomic

    write_text_atomic(path, json.dumps(result, indent=1))
    return result


def squeeze_table(out: Path) -> list[dict[str, Any]]:
    """Per seed: {level: successes} and the episodes per level; [] when squeeze.json is absent."""
    path = Path(out) / "squeeze.json"
    rows: dict[int, dict[str, Any]] = {}
    for r in _rows(path):
        row = rows.setdefault(int(r["seed"]), {"seed": int(r["seed"]), "episodes": r["episodes"], "levels": {}})
        row["levels"][f"{float(r['level'])}{' hidden' if r.get('hidden') else ''}"] = r["successes"]
    return [rows[s] for s in sorted(rows)]
