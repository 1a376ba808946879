"""How far an episode got (`teleop.sim.stage`): the probe's stage order, first steps and drop rule on a
scripted watch, the ladder report's table from cell files, and real episodes of the simulator."""

from __future__ import annotations

from typing import Any

import pytest

from teleop.sim.stage import STAGES, StageProbe, count_failure_stages
from tools.ladder_report import failure_stages


class ScriptedWatch:
    """Stands in for GraspWatch: (distance [m], links touching, lifted) per step."""

    def __init__(self, script: list[tuple[float, int, bool]]) -> None:
        self.script, self.k = script, 0

    def nearest_link_m(self) -> float:
        return self.script[self.k][0]

    def links_touching(self) -> int:
        return self.script[self.k][1]

    def lifted(self) -> bool:
        return self.script[self.k][2]

    def advance(self) -> None:
        self.k += 1


def _run(script: list[tuple[float, int, bool]], success: bool) -> Any:
    w = ScriptedWatch(script)
    probe = StageProbe(w, w.lifted)  # type: ignore[arg-type]
    for _ in script:
        probe.step()
        w.advance()
    return probe, probe.finish(success)


def test_the_furthest_stage_and_when_each_was_first_reached() -> None:
    script = [(0.3, 0, False), (0.08, 0, False), (0.05, 1, False), (0.04, 2, False), (0.04, 3, True), (0.3, 0, False)]
    probe, st = _run(script, success=False)
    assert st.furthest == "lifted"
    assert st.first_step == {"near": 1, "touched": 2, "held": 3, "lifted": 4}
    assert st.lost  # held up at step 4, gone at the last step, and a failure: a drop
    assert probe.finish(False).furthest == "far"  # finish() starts the next episode afresh


def test_a_success_that_ends_released_is_not_lost_and_stages_need_their_predecessors() -> None:
    _, st = _run([(0.05, 2, False), (0.05, 2, True), (0.2, 0, False)], success=True)
    assert st.furthest == "lifted" and not st.lost
    # lifted off its rest but touched by one link only (pushed, knocked over): not held, so not "lifted"
    _, st = _run([(0.05, 1, True)], success=False)
    assert st.furthest == "touched" and not st.lost
    # a hand link touching a large object whose origin is far (a drawer's handle) is near it
    _, st = _run([(0.4, 1, False)], success=False)
    assert st.first_step == {"near": 0, "touched": 0}
    _, st = _run([(0.5, 0, False)] * 3, success=False)
    assert st.furthest == "far" and st.first_step == {} and not st.lost


def test_failure_stages_pools_failed_rollouts_over_seeds() -> None:
    def ep(outcome: str, stage: str, lost: bool = False) -> dict[str, Any]:
        return {"outcome": outcome, "stage": stage, "lost": lost}

    cells = {
        "bc": {
            0: {"eval_episodes": [ep("success", "lifted"), ep("timeout", "touched"), ep("timeout", "lifted", True)]},
            1: {"eval_episodes": [ep("timeout", "touched"), ep("timeout", "far")]},
        },
        "whirl": {0: {"eval_episodes": [{"outcome": "timeout"}]}},  # evaluated before stages were recorded
    }
    out = failure_stages(cells, ["bc", "whirl"])
    assert out == {"bc": {"far": 1, "near": 0, "touched": 2, "held": 0, "lifted": 1, "lost": 1, "failed": 4}}
    assert set(out["bc"]) == {*STAGES, "lost", "failed"}
    assert count_failure_stages([]) is None and count_failure_stages([ep("success", "lifted")]) is None


@pytest.mark.parametrize("task", ["pick_cube", "pull_drawer"])
def test_real_episodes_expert_reaches_lifted_and_a_still_arm_stays_far(task: str) -> None:
    from tools.sim_session import SimSessionConfig, run_sim_session

    demo = run_sim_session(SimSessionConfig(task=task, episodes=1, role="demonstrate", seed=0)).episodes[0]
    assert demo.outcome == "success" and demo.stage == "lifted" and not demo.lost
    k = demo.stage_steps
    assert k["near"] <= k["touched"] <= k["held"] <= k["lifted"] < demo.steps
    if task == "pick_cube":  # nobody at the pedal, the arm held still at its reset pose: it never gets near
        still = run_sim_session(SimSessionConfig(task=task, episodes=1, operator=False, seed=0)).episodes[0]
        assert still.outcome == "timeout" and still.stage == "far" and still.stage_steps == {}
