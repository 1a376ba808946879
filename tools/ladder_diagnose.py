"""`whirl experiment diagnose --output DIR`: does each trained cell's critic know which way its residual should go?

On the seed's demonstration states, with the prior's action a_bc there (temporal ensembling, per episode) and on an
image ladder the cameras' recorded frames (`tools.demo_states`):

- `grad_p50`: the median norm of dQ/du, the gradient of the critic's min-Q w.r.t. the arm position residual at
  zero residual, per unit u of the residual's full scale (a_pos = a_bc + arm_scale * u);
- `penalty_grad_full`: the L2 penalty's gradient at full scale, 2 alpha_arm arm_scale^2 per unit (times the
  anneal's factor at the end of training), so
  `grad_p50 / penalty_grad_full` is the residual fraction where the two balance (the actor's optimum if the
  gradient held still);
- `cos_mean`, `cos_pos_frac`: the cosine between that gradient and the demonstrator's correction of the prior,
  (a_demo - a_bc)[0:3], where it exceeds `min_correction_m`: > 0 when the critic points the residual toward what
  the demonstrator did;
- `correction_p50_m`: the median size of that correction [m], to compare with the residual's full scale;
- `use_init`, `use_trained`: the deterministic residual's mean |.| as a fraction of full scale ({"arm",
  "synergy"}) before training (the cell's own initialisation: the agent is seeded by the cell's seed) and after;
  `init_trained_corr`: per residual dimension (6 arm, then K synergies) the correlation over those states
  between the two, so how much of the trained residual is its initialisation;
- the hand, likewise: `hand_grad_p50`, the median norm of dQ/dv w.r.t. the synergy residual at zero, per unit v
  of its full scale (z_hand = synergy_scale * v, so d hand / dv = synergy_scale W^T there), against
  `hand_penalty_grad_full` = 2 alpha_hand synergy_scale^2 (`hand_balance_fraction`); and on a pick task, on the
  states with the flange within `near_m` of the object (where the grasp is made), `hand_cos_close`: the mean
  cosine between dQ/dv and the prior's own closing direction W (a_bc,hand - q_open) (the squeeze of `whirl
  experiment squeeze`): > 0 when the critic asks for a firmer grip than the prior's (None where the observation holds
  no task state: the object's place is not in it).

Written to DIR/diagnose.json; one line per cell on stdout.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from learning.networks import ARM_DIM
from retarget.errors import ConfigError
from tools.result_files import malformed, read_record

if TYPE_CHECKING:
    from tools.demo_states import DemoStates


def diagnose_cell(
    out: Path, method: str, seed: int, min_correction_m: float = 2e-3, near_m: float = 0.2
) -> dict[str, Any]:
    import torch

    from calibration.reference import REFERENCE_Q
    from learning.arm_carry import arm_carry
    from teleop.action import HAND
    from teleop.observation import FLANGE_POS
    from teleop.sim.registry import PICK_TASKS
    from tools.demo_states import demo_states
    from tools.experiment import trained_cell_agent
    from tools.squeeze import OBJECT_POS

    cell = json.loads((out / "cells" / f"{method}_seed{seed}.json").read_text())
    cfg, agent, batch = trained_cell_agent(out, seed, method)  # (the cell's config, penalties and anneal included)
    prior, res = agent.prior, agent.config.residual
    demos = demo_states(batch, agent, arm_carry(res))  # (with an increment arm residual, its bases)
    a_bc_np = demos.a_bc
    a_bc = torch.as_tensor(a_bc_np, dtype=torch.float32)
    a = a_bc.clone().requires_grad_(True)
    z = demos.encode(agent)
    q = agent.critic(z, agent.features(a, a_bc)).min(0).values
    (g,) = torch.autograd.grad(q.sum(), a)
    g_u = g[:, :3].double().numpy() * res.arm_scale  # (N, 3) dQ per unit of full-scale residual
    d = demos.action[:, :3] - a_bc_np[:, :3]  # (N, 3) [m] the demonstrator's correction of the prior
    g_norm, d_norm = np.linalg.norm(g_u, axis=1), np.linalg.norm(d, axis=1)
    sel = d_norm > min_correction_m
    cos = (g_u[sel] * d[sel]).sum(1) / (g_norm[sel] * d_norm[sel] + 1e-12)
    from learning.agent import WhirlAgent

    start = WhirlAgent(agent.config, agent.obs_dim, agent.actor.synergy, prior)  # (seeded: the cell's start)
    r0, r1 = (_residual_units(x, demos, a_bc) for x in (start, agent))
    corr = [float(np.corrcoef(r0[:, j], r1[:, j])[0, 1]) for j in range(r0.shape[1])]
    k = res.penalty_factor(int(cell.get("learner", {}).get("updates", 0)))  # the anneal's factor at the end
    pen = 2.0 * k * res.alpha_arm * res.arm_scale**2
    W = agent.actor.synergy.double().numpy()  # (K, 16)
    g_v = res.synergy_scale * g[:, HAND].double().numpy() @ W.T  # (N, K) dQ per unit of full-scale synergy residual
    pen_hand = 2.0 * k * res.alpha_hand * res.synergy_scale**2
    gv_norm = np.linalg.norm(g_v, axis=1)
    close = (a_bc_np[:, HAND] - np.asarray(REFERENCE_Q["open"])) @ W.T  # (N, K) the prior's closing, in synergies
    cos_close = None
    if cfg.task in PICK_TASKS and cfg.task_state:  # (the object's place is in the observation's task state)
        near = np.linalg.norm(demos.obs[:, FLANGE_POS] - demos.obs[:, OBJECT_POS], axis=1) < near_m
        near &= np.linalg.norm(close, axis=1) > 1e-6
        c = (g_v[near] * close[near]).sum(1) / (gv_norm[near] * np.linalg.norm(close[near], axis=1) + 1e-12)
        cos_close = float(c.mean()) if near.any() else None
    return {
        "method": method,
        "seed": seed,
        "states": len(demos),
        "states_without_frames": demos.dropped,
        "grad_p50": float(np.median(g_norm)),
        "penalty_grad_full": pen,
        "balance_fraction": float(np.median(g_norm) / pen) if pen > 0 else None,
        "cos_mean": float(cos.mean()) if len(cos) else None,
        "cos_pos_frac": float((cos > 0).mean()) if len(cos) else None,
        "corrections": int(sel.sum()),
        "correction_p50_m": float(np.median(d_norm)),
        "arm_scale_m": res.arm_scale,
        "eval_residual_arm_mean": cell.get("residual_usage", {}).get("arm_mean"),
        "use_init": {"arm": float(np.abs(r0[:, :ARM_DIM]).mean()), "synergy": float(np.abs(r0[:, ARM_DIM:]).mean())},
        "use_trained": {"arm": float(np.abs(r1[:, :ARM_DIM]).mean()), "synergy": float(np.abs(r1[:, ARM_DIM:]).mean())},
        "init_trained_corr": corr,
        "hand_grad_p50": float(np.median(gv_norm)),
        "hand_penalty_grad_full": pen_hand,
        "hand_balance_fraction": float(np.median(gv_norm) / pen_hand) if pen_hand > 0 else None,
        "hand_cos_close": cos_close,
    }


def diagnose_table(out: Path) -> list[dict[str, Any]]:
    """The report's rows of DIR/diagnose.json (sorted by method, seed); [] when diagnose was not run."""
    path = Path(out) / "diagnose.json"
    if not path.is_file():
        return []
    keys = ("method", "seed", "balance_fraction", "cos_mean", "hand_balance_fraction", "hand_cos_close",
            "use_init", "use_trained")  # fmt: skip
    redo = "delete it to diagnose afresh (`whirl experiment diagnose`), or restore it"
    raw = read_record(path, redo, list)
    try:
        rows = [{k: r.get(k) for k in keys} for r in raw or []]
        return sorted(rows, key=lambda r: (str(r["method"]), int(r["seed"])))
    except (TypeError, ValueError, AttributeError) as exc:
        raise malformed(path, exc, redo) from None


def _residual_units(agent: Any, demos: DemoStates, a_bc: Any) -> np.ndarray:
    """(N, 6 + K) the deterministic residual [delta_arm / arm_scale, z_hand / synergy_scale] on those states."""
    import torch

    res = agent.config.residual
    with torch.no_grad():
        s = agent.actor(demos.encode(agent), a_bc, deterministic=True)
    arm, syn = s.delta_arm.double().numpy() / res.arm_scale, s.z_hand.double().numpy() / res.synergy_scale
    return np.concatenate([arm, syn], axis=1)


def diagnose(output: str | Path) -> list[dict[str, Any]]:
    out = Path(output)
    cells = sorted((out / "cells").glob("*.pt"))
    if not cells:
        raise ConfigError(f"{out} has no trained cells (cells/*.pt): run `whirl experiment ladder --output {out}`")
    from tools.experiment import load_ladder_config

    load_ladder_config(out)  # (a ConfigError where out holds no ladder)
    rows = []
    for f in cells:
        method, seed = f.stem.rsplit("_seed", 1)
        r = diagnose_cell(out, method, int(seed))
        rows.append(r)
        bal = "-" if r["balance_fraction"] is None else f"{r['balance_fraction']:.1%}"
        cos = "-" if r["cos_mean"] is None else f"{r['cos_mean']:+.3f} (> 0 at {r['cos_pos_frac']:.0%})"
        print(
            f"{method:12s} seed {seed}: |dQ/du| p50 {r['grad_p50']:.4f} vs penalty {r['penalty_grad_full']:.3f} at "
            f"full scale (balance at {bal} of scale); cos(dQ/du, demo - prior) {cos}; "
            f"|demo - prior| p50 {1e3 * r['correction_p50_m']:.1f} mm vs full scale {1e3 * r['arm_scale_m']:.1f} mm; "
            f"residual use arm {r['use_init']['arm']:.3f} -> {r['use_trained']['arm']:.3f}, synergies "
            f"{r['use_init']['synergy']:.3f} -> {r['use_trained']['synergy']:.3f} (init-trained correlation "
            f"{min(r['init_trained_corr']):+.2f} .. {max(r['init_trained_corr']):+.2f}); hand |dQ/dv| p50 "
            f"{r['hand_grad_p50']:.4f} vs penalty {r['hand_penalty_grad_full']:.3f}"
            + ("" if r["hand_cos_close"] is None else f", cos(dQ/dv, the prior's closing) {r['hand_cos_close']:+.3f}")
        )
    (out / "diagnose.json").write_text(json.dumps(rows, indent=1))
    return rows
