"""`whirl experiment intervention-head`: does the world model's intervention head foresee the operator's takeovers?

The actor's J_WM penalises p_intv (`eq:actor_wm_utility`); it can only steer the residual away from takeovers if
the head ranks the states before one above the rest. For each trained cell with a world model (whirl, whirl_ai0:
both train the head; alpha_i = 0 only drops it from the actor), new rollouts with the operator at the pedal: the
cell's agent acts as in training (sampling; frozen, no learner), on placements of its own (seed 50000 + 100 s),
the session recorded to a temporary file and read back like any session. Scored on every autonomous step whose
next-step label is supervision (i_t = 0, m_t = 1), as the head is trained:
- `auc_next`: ROC AUC of p_intv(z_t, a_t) for i_{t+1} = 1 (Mann-Whitney with ties; 0.5: no ranking);
- `auc_within`: the same for "a takeover within the next `horizon` steps" (the operator's reaction delay puts the
  visible cause up to 0.45 s before the press; more positives, a steadier estimate);
- `auc_u_within`: the ensemble disagreement u as the predictor instead (the actor's other risk term);
- the mean p_intv before a takeover and elsewhere, and the base rate, i.e. the head's calibration;
- `reach_within`: the authority the actor has over it. On the steps before a takeover, the mean p_intv with the
  residual at zero and at the residual (anywhere in its range) that minimises or maximises it: if even the best
  residual cannot lower p_intv there, J_WM's intervention term cannot steer the policy away;
- `init`: the same scores of the cell's world model at initialisation (seeded as the cell's start): the control
  a trained head has to beat.
With `steer` N, the causal question behind the last one: N more HIL rollouts per policy on the same placements
(seed 60000 + 100 s), for the prior alone (residual 0), the trained actor (deterministic, as evaluated) and
`HeadGreedyPolicy`, which at every step takes the residual in the actor's range that minimises the head's p_intv.
If following the head lowers the operator's real takeovers below the prior's, the head's sense of the action is
causal and the actor's intervention term has something to learn from; if not, it steers a prediction only.
On an image ladder the rollouts record the cameras, each scored step is read with its recorded frames (a step
without a frame of every camera is left out, as replay leaves it out) and the greedy policies see the loop's.
Written to DIR/intervention_head.json (cells already there are kept).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from learning.online import AgentActs
from retarget.errors import ConfigError
from tools.result_files import malformed, read_record
from tools.worker_pool import init_worker, worker_pool

#: Methods whose agents hold a trained world model.
WM_METHODS = ("whirl", "whirl_ai0")


def roc_auc(score: NDArray[np.float64], positive: NDArray[np.bool_]) -> float | None:
    """P(score of a positive > score of a negative) + 0.5 P(tie), from average ranks; None without both classes."""
    from scipy.stats import rankdata

    n1 = int(positive.sum())
    n0 = len(positive) - n1
    if n1 == 0 or n0 == 0:
        return None
    ranks = rankdata(score)
    return float((ranks[positive].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def takeover_within(label: NDArray[np.float64], episode: NDArray[np.int64], horizon: int) -> NDArray[np.bool_]:
    """(N,) for each row: a labelled (operator) step among the next `horizon` rows of its episode. Rows are in
    recording order (`load_transitions`: episode by episode, step by step)."""
    out = np.zeros(len(label), dtype=bool)
    human = label == 1
    for e in np.unique(episode):
        idx = np.flatnonzero(episode == e)
        h = human[idx].astype(np.int64)
        c = np.concatenate([[0], np.cumsum(h)])  # c[j]: operator steps among the episode's first j rows
        j = np.arange(len(idx))
        out[idx] = c[np.minimum(j + 1 + horizon, len(idx))] - c[j + 1] > 0
    return out


def score_head(agent: Any, batch: Any, horizon: int, chunk: int = 2048, authority: bool = True) -> dict[str, Any]:
    """The head's scores on a recorded session's transitions (see the module docstring); with `authority`, also
    `reach_within` (`residual_reach` on the steps before a takeover)."""
    import torch

    from learning.arm_carry import arm_carry
    from tools.demo_states import recorded_inputs

    a_bc, imgs = recorded_inputs(batch, agent, arm_carry(agent.config.residual))
    within = takeover_within(batch.label, batch.episode, horizon)
    sel = (batch.label == 0) & (batch.mask == 1) & np.isfinite(batch.next_label)
    if imgs is not None:
        sel &= imgs.ok  # (a step without a frame of every camera is scored nowhere, as replay leaves it out)
        chunk = min(chunk, 256)  # (the image trunks' activations grow with the chunk)
    y_next, y_within = batch.next_label[sel] == 1, within[sel]
    p, u, zs = [], [], []
    rows = np.flatnonzero(sel)
    with torch.no_grad():
        for k in range(0, len(rows), chunk):
            r = rows[k : k + chunk]
            img = None if imgs is None else torch.from_numpy(imgs.images[r])  # (a state encoder ignores them)
            z = agent.encode(torch.as_tensor(batch.obs[r], dtype=torch.float32), images=img)
            a = torch.as_tensor(batch.action[r], dtype=torch.float32)
            out = agent.world_model(z, agent.features(a, torch.as_tensor(a_bc[r], dtype=torch.float32)))
            p.append(torch.sigmoid(out.intervention_logit).double().numpy())
            u.append(out.disagreement.double().numpy())
            zs.append(z)
    p_all = np.concatenate(p) if p else np.zeros(0)
    u_all = np.concatenate(u) if u else np.zeros(0)
    ahead = np.flatnonzero(y_within)  # the steps before a takeover: the head's p_intv there, at the residual's extremes
    if authority and len(ahead):
        reach = residual_reach(agent, torch.cat(zs)[ahead], a_bc[rows[ahead]])
    else:
        reach = None

    def mean(x: NDArray[np.float64]) -> float | None:
        return float(x.mean()) if len(x) else None

    return {
        "steps": int(sel.sum()),
        "takeovers_next": int(y_next.sum()),
        "steps_within": int(y_within.sum()),
        "base_rate_next": mean(y_next.astype(np.float64)),
        "auc_next": roc_auc(p_all, y_next),
        "auc_within": roc_auc(p_all, y_within),
        "auc_u_within": roc_auc(u_all, y_within),
        "p_intv_before_takeover": mean(p_all[y_next]),
        "p_intv_elsewhere": mean(p_all[~y_next]),
        "p_intv_within": mean(p_all[y_within]),
        "reach_within": reach,
    }


def residual_reach(agent: Any, z: Any, base: NDArray[np.float64], steps: int = 60) -> dict[str, float]:
    """How far the residual's whole range moves p_intv on the states of latents `z` (N, d_z): the mean p_intv with
    the residual at zero, and at the (6 + K)-dim squashed residual that minimises / maximises it (Adam on the
    pre-tanh value, from zero, through the frozen world model; the actor's own map from squashed values to the
    action)."""
    import torch

    b = torch.as_tensor(base, dtype=torch.float32)

    def p_intv(x: torch.Tensor) -> torch.Tensor:
        delta, _, _ = agent.actor.residual(torch.tanh(x))
        out = agent.world_model(z, agent.features(b + delta, b), detach=True)
        return torch.sigmoid(out.intervention_logit)

    reach: dict[str, float] = {}
    with torch.no_grad():
        reach["zero"] = float(p_intv(torch.zeros(len(z), 6 + agent.actor.k)).mean())
    for name, sign in (("min", 1.0), ("max", -1.0)):
        x = torch.zeros(len(z), 6 + agent.actor.k, requires_grad=True)
        opt = torch.optim.Adam([x], lr=0.2)
        for _ in range(steps):
            opt.zero_grad()
            (sign * p_intv(x).sum()).backward()
            opt.step()
        with torch.no_grad():
            reach[name] = float(p_intv(x).mean())
    return reach


#: What `HeadGreedyPolicy` minimises: the head's p_intv alone, or the actor's own world-model loss
#: (`eq:actor_wm_loss`: -g_u J_WM, the gate a constant weight, with the agent's alpha_d, alpha_i, alpha_u).
OBJECTIVES = ("p_intv", "actor_wm")


class HeadGreedyPolicy(AgentActs):
    """The prior's action plus, at each step, the residual (anywhere in the actor's range) that minimises
    `objective` there: the best of `steps` Adam steps on the pre-tanh residual from 0 (0 included), through the
    frozen world model. With cameras it sees the loop's frames as `AgentPolicy` does (a step without them: the
    state prior alone, or no action where the prior sees the cameras)."""

    def __init__(self, agent: Any, steps: int = 15, lr: float = 0.3, objective: str = "p_intv") -> None:
        if agent.prior is None or agent.carry is not None:
            raise ConfigError("HeadGreedyPolicy needs the agent's prior and the offset arm residual (arm_mode offset)")
        if objective not in OBJECTIVES:
            raise ConfigError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
        super().__init__(agent, deterministic=True)
        self.steps, self.lr, self.objective = steps, lr, objective

    def _loss(self, out: Any) -> Any:
        if self.objective == "p_intv":
            return out.intervention_logit.sum()  # (minimising the logit minimises p_intv)
        from learning import losses as L

        ag, c = self.agent, self.agent.config.ac
        t = ag.wm_terms(out)
        return L.actor_wm_loss(t.gate, L.wm_utility(t.r_hat, t.d_hat, t.p_intv, t.u, c.alpha_d, ag.config.alpha_i,
                                                    c.alpha_u))  # fmt: skip

    def __call__(self, obs: NDArray[np.float64]) -> Any:
        import torch

        from teleop.mux import PolicyOutput

        ag, prior = self.agent, self.agent.prior
        assert prior is not None  # (checked at construction)
        images = None if self.frames is None else self.frames.at(self._now)
        if self.frames is not None and images is None:
            out = self._without_image(obs)
            return None if out is None else PolicyOutput(*out)
        a_bc = prior.act(obs, images) if getattr(prior, "cameras", ()) else prior.act(obs)
        img = None if images is None else torch.from_numpy(images).unsqueeze(0)
        with torch.no_grad():
            z = ag.encode(torch.as_tensor(np.asarray(obs, dtype=np.float32)).view(1, -1), images=img)
        b = torch.as_tensor(np.asarray(a_bc, dtype=np.float32)).view(1, -1)
        x = torch.zeros(1, 6 + ag.actor.k, requires_grad=True)
        opt = torch.optim.Adam([x], lr=self.lr)
        best, best_delta = float("inf"), None
        for k in range(self.steps + 1):  # (the best iterate, the zero residual included: never worse than the prior)
            opt.zero_grad()
            delta, _, _ = ag.actor.residual(torch.tanh(x))
            loss = self._loss(ag.world_model(z, ag.features(b + delta, b), detach=True))
            value = float(loss.detach())
            if value < best:
                best, best_delta = value, delta.detach()
            if k < self.steps:
                loss.backward()
                opt.step()
        assert best_delta is not None
        return PolicyOutput(np.asarray(a_bc, dtype=np.float64) + best_delta[0].double().numpy(), a_bc)


#: The policies `--steer` compares, on the same placements.
STEER_POLICIES = ("prior", "trained", "head_greedy", "wm_greedy")


#: Adam steps per control step of the greedy policies, unless told (`--steer-steps`).
GREEDY_STEPS = 15


def steer_cell(
    cfg: Any,
    agent: Any,
    seed: int,
    method: str,
    episodes: int,
    names: tuple[str, ...] = STEER_POLICIES,
    greedy_steps: int = GREEDY_STEPS,
) -> dict[str, dict[str, Any]]:
    """HIL rollouts on the same placements by the prior alone, the trained actor and `HeadGreedyPolicy` on p_intv
    (head_greedy) and on the actor's world-model loss (wm_greedy), each with `greedy_steps` Adam steps a control
    step; `names`: which of them."""
    from learning.online import AgentPolicy
    from tools.sim_session import run_sim_session

    make = {
        "prior": lambda: AgentPolicy(agent, deterministic=True, parts=()),
        "trained": lambda: AgentPolicy(agent, deterministic=True),
        "head_greedy": lambda: HeadGreedyPolicy(agent, steps=greedy_steps),
        "wm_greedy": lambda: HeadGreedyPolicy(agent, steps=greedy_steps, objective="actor_wm"),
    }
    rows = {}
    for name in names:
        t0 = time.perf_counter()
        policy = make[name]()
        rep = run_sim_session(
            cfg.session(episodes=episodes, role="intervene", operator=True, seed=60_000 + 100 * seed, method=method),
            policy,  # type: ignore[arg-type]
        )  # fmt: skip
        eps = rep.episodes
        steps, human = sum(e.steps for e in eps), sum(e.human_steps for e in eps)
        rows[name] = {
            "episodes": len(eps), "successes": rep.successes, "steps": steps, "human_steps": human,
            "takeovers": sum(rep.operator_takeovers.values()), "operator_takeovers": rep.operator_takeovers,
            "takeovers_per_1000_autonomous": 1000 * sum(rep.operator_takeovers.values()) / max(1, steps - human),
            "placements": [e.placement for e in eps], "wall_s": round(time.perf_counter() - t0, 1),
            "steps_without_image": policy.steps_without_image,  # (a camera's frame late: `AgentActs`)
        }  # fmt: skip
        if name.endswith("_greedy"):
            rows[name]["greedy_steps"] = greedy_steps
    return rows


def _steered_with(row: dict[str, Any], greedy_steps: int) -> bool:
    """Whether the greedy rollouts a row holds took `greedy_steps` Adam steps (rows before the option: 15)."""
    steer = row.get("steer", {})
    return all(steer[k].get("greedy_steps", GREEDY_STEPS) == greedy_steps for k in steer if k.endswith("_greedy"))


def steer_more(out: str, row: dict[str, Any], steer: int, greedy_steps: int = GREEDY_STEPS) -> dict[str, Any]:
    """A scored row whose `steer` lacks some of `STEER_POLICIES`: run those (the others' rollouts are kept)."""
    from tools.experiment import trained_cell_agent

    init_worker()
    method, seed = row["method"], int(row["seed"])
    cfg, agent, _ = trained_cell_agent(out, seed, method)
    missing = tuple(n for n in STEER_POLICIES if n not in row.get("steer", {}))
    added = steer_cell(cfg, agent, seed, method, steer, missing, greedy_steps)
    row = {**row, "steer": {**row.get("steer", {}), **added}}
    print(f"{method} seed {seed} steer, added: " + "; ".join(
        f"{k} {row['steer'][k]['takeovers']} takeovers, {row['steer'][k]['successes']}/{steer}" for k in missing
    ), flush=True)  # fmt: skip
    return row


def score_cell(
    out: str, method: str, seed: int, episodes: int, horizon: int, steer: int = 0, greedy_steps: int = GREEDY_STEPS
) -> dict[str, Any]:
    from learning.agent import WhirlAgent
    from learning.online import AgentPolicy
    from teleop.record.reader import load_transitions
    from tools.experiment import trained_cell_agent
    from tools.sim_session import run_sim_session

    init_worker()
    t0 = time.perf_counter()
    cfg, agent, _ = trained_cell_agent(out, seed, method)
    start = WhirlAgent(agent.config, agent.obs_dim, agent.actor.synergy, agent.prior)  # (seeded: the cell's start)
    with tempfile.TemporaryDirectory(prefix="whirl-head-") as tmp:
        rep = run_sim_session(
            cfg.session(episodes=episodes, role="intervene", operator=True, seed=50_000 + 100 * seed, record=tmp,
                        method=method),
            AgentPolicy(agent, deterministic=False),
        )  # fmt: skip
        batch = load_transitions(tmp)
        trained = score_head(agent, batch, horizon)  # (in the block: an image ladder's frames are read from tmp)
        init = score_head(start, batch, horizon, authority=False)
    row = {"method": method, "seed": seed, "episodes": len(rep.episodes), "horizon": horizon,
           "successes": rep.successes, "operator_takeovers": rep.operator_takeovers, **trained,
           "init": init}  # fmt: skip
    row["wall_s"] = round(time.perf_counter() - t0, 1)  # (the rollouts and both scorings; not the steer rollouts)
    print(
        f"{method} seed {seed}: {trained['steps']} steps, {trained['takeovers_next']} takeovers; AUC next "
        f"{_fmt(trained['auc_next'])} (init {_fmt(row['init']['auc_next'])}), within {horizon} "
        f"{_fmt(trained['auc_within'])} (init {_fmt(row['init']['auc_within'])}), u {_fmt(trained['auc_u_within'])}",
        flush=True,
    )
    if steer:
        row["steer"] = steer_cell(cfg, agent, seed, method, steer, greedy_steps=greedy_steps)
        print(f"{method} seed {seed} steer: " + "; ".join(
            f"{k} {v['takeovers']} takeovers, {v['successes']}/{v['episodes']}" for k, v in row["steer"].items()
        ), flush=True)  # fmt: skip
    return row


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def _reach(r: dict[str, float] | None) -> str:
    return "-" if r is None else f"{_p(r['zero'])} / {_p(r['min'])} / {_p(r['max'])}"


def _p(x: float | None) -> str:
    return "-" if x is None else f"{x:.2g}"


def _read_done(path: Path) -> dict[tuple[str, int], dict[str, Any]]:
    redo = "delete it to measure the intervention head afresh (`whirl experiment intervention-head`), or restore it"
    raw = read_record(path, redo)
    try:
        return {} if raw is None else {(r["method"], int(r["seed"])): r for r in raw["cells"]}
    except (KeyError, TypeError, ValueError) as exc:
        raise malformed(path, exc, redo) from None


def intervention_head(
    output: str | Path,
    episodes: int = 20,
    horizon: int = 10,
    jobs: int = 2,
    steer: int = 0,
    steer_steps: int = GREEDY_STEPS,
) -> dict[str, Any]:
    """Score the intervention head of every trained whirl / whirl_ai0 cell of a ladder folder; with `steer`, the
    greedy policies take `steer_steps` Adam steps each control step (a row steered with other steps is redone)."""
    out = Path(output)
    if episodes < 1 or horizon < 1 or jobs < 1 or steer < 0 or steer_steps < 1:
        raise ConfigError(
            "episodes, horizon, jobs and steer_steps must be >= 1 and steer >= 0, got "
            f"{episodes}, {horizon}, {jobs}, {steer_steps} and {steer}"
        )
    from tools.experiment import load_ladder_config

    load_ladder_config(out)  # (a ConfigError where out holds no ladder)
    found = sorted(
        (m, int(s)) for m, s in (p.stem.rsplit("_seed", 1) for p in out.glob("cells/*_seed*.pt")) if m in WM_METHODS
    )
    if not found:
        raise ConfigError(f"{out}/cells has no trained agent with a world model ({', '.join(WM_METHODS)}; *.pt)")
    path = out / "intervention_head.json"
    done = {  # (a cell scored with other settings, or before `reach_within` was measured, is scored again)
        k: r for k, r in _read_done(path).items()
        if r.get("episodes") == episodes and r.get("horizon") == horizon and "reach_within" in r
        and (not steer or r.get("steer", {}).get("prior", {}).get("episodes") in (None, steer))
    }  # fmt: skip
    if steer:  # (greedy rollouts with other Adam steps are dropped; the rest of the row is kept and completed)
        for k, r in done.items():
            if not _steered_with(r, steer_steps):
                done[k] = {**r, "steer": {n: v for n, v in r["steer"].items() if not n.endswith("_greedy")}}
    todo = [c for c in found if c not in done]
    more = [done[c] for c in found if c in done and steer and not set(STEER_POLICIES) <= set(done[c].get("steer", {}))]
    args = [(str(out), m, s, episodes, horizon, steer, steer_steps) for m, s in todo]
    if jobs == 1 or len(todo) + len(more) <= 1:
        rows = [score_cell(*a) for a in args] + [steer_more(str(out), r, steer, steer_steps) for r in more]
    else:
        with worker_pool(jobs) as pool:
            jobs_ = [pool.submit(score_cell, *a) for a in args] + [
                pool.submit(steer_more, str(out), r, steer, steer_steps) for r in more
            ]
            rows = [j.result() for j in jobs_]
    done |= {(r["method"], r["seed"]): r for r in rows}
    result = {"cells": [done[k] for k in sorted(done)]}
    from learning.checkpoint import write_text_atomic

    write_text_atomic(path, json.dumps(result, indent=1))
    return result


def head_table(out: Path) -> list[dict[str, Any]]:
    """The report's rows of DIR/intervention_head.json, sorted by (method, seed); [] when it was not run."""
    rows = _read_done(Path(out) / "intervention_head.json")
    return [rows[k] for k in sorted(rows)]


def head_lines(rows: list[dict[str, Any]], labels: dict[str, str]) -> list[str]:
    """The report's section: per cell, the trained head's AUCs against its initialisation's, and its calibration."""
    if not rows:
        return []
    h = rows[0]["horizon"]
    lines = [
        "",
        "## Does the intervention head foresee takeovers? (`whirl experiment intervention-head`: new HIL rollouts "
        "of each trained agent; ROC AUC on its autonomous steps, trained / at initialisation)",
        "",
        f"| method | seed | rollouts | steps | takeovers | AUC p_intv, next step | AUC p_intv, within {h} steps | "
        f"AUC u, within {h} steps | p_intv before a takeover / elsewhere (base rate) | "
        f"p_intv within {h} steps of one: residual 0 / lowest / highest it reaches |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        i = r["init"]
        lines.append(
            f"| {labels.get(r['method'], r['method'])} | {r['seed']} | {r['episodes']} | {r['steps']} "
            f"| {r['takeovers_next']} | {_fmt(r['auc_next'])} / {_fmt(i['auc_next'])} "
            f"| {_fmt(r['auc_within'])} / {_fmt(i['auc_within'])} | {_fmt(r['auc_u_within'])} / "
            f"{_fmt(i['auc_u_within'])} | {_p(r['p_intv_before_takeover'])} / {_p(r['p_intv_elsewhere'])} "
            f"({_p(r['base_rate_next'])}) | {_reach(r.get('reach_within'))} |"
        )
    steered = [r for r in rows if r.get("steer")]
    if steered:
        names = {"prior": "prior alone", "trained": "trained actor", "head_greedy": "residual minimising p_intv",
                 "wm_greedy": "residual minimising the actor's world-model loss"}  # fmt: skip
        lines += [
            "",
            "Following the head (`--steer`): HIL rollouts on the same placements; operator takeovers (per 1000 "
            "autonomous steps), successes.",
            "",
            "| method | seed | " + " | ".join(names.values()) + " |",
            "|---|---|" + "---|" * len(names),
        ]
        for r in steered:
            cols = [
                f"{v['takeovers']} ({v['takeovers_per_1000_autonomous']:.1f}), {v['successes']}/{v['episodes']}"
                if v is not None
                else "-"
                for v in (r["steer"].get(k) for k in names)
            ]
            lines.append(f"| {labels.get(r['method'], r['method'])} | {r['seed']} | " + " | ".join(cols) + " |")
    return lines
