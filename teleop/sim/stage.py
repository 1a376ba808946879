"""How far an episode got, from the simulator state: the furthest stage of a grasp it reached.

A failed rollout says only "timeout"; this says where it failed, which is what a residual must fix:
never near the object, near it but never touching, touching but never held (a closure on air or a
knock), held but never off its rest (no lift / no pull), or held up and then lost (a drop). Read at each
20 Hz step from the same task hooks the simulated operator judges by (`teleop.sim.registry.operator_hooks`),
never from the policy.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from teleop.sim.operator import GraspWatch, OperatorConfig

# In order: an episode's stage is the last of these it reached.
STAGES = ("far", "near", "touched", "held", "lifted")


@dataclass(frozen=True)
class EpisodeStage:
    furthest: str  # one of STAGES
    first_step: dict[str, int]  # the 20 Hz step at which each stage reached was first seen
    lost: bool  # a failure that was lifted at some step and at its last step no longer held up (a drop)


class StageProbe:
    """Call `step()` once per 20 Hz transition and `finish()` at each episode end. The thresholds are the
    simulated operator's own: near, a hand link (body origin) within `miss_near_m` of the object or any hand
    link touching it; held, at least `held_links` links on it."""

    def __init__(
        self, watch: GraspWatch, lifted: Callable[[], bool] | None, operator: OperatorConfig | None = None
    ) -> None:
        self.watch, self.lifted = watch, lifted
        c = operator or OperatorConfig()
        self.near_m, self.held_links = c.miss_near_m, c.held_links
        self._k = 0
        self._first: dict[str, int] = {}
        self._up_now = False

    def step(self) -> None:
        touching = self.watch.links_touching()
        # (body origins: a large object's origin, the drawer's handle, may stay far from a hand touching it)
        near = touching > 0 or self.watch.nearest_link_m() <= self.near_m
        held = touching >= self.held_links
        self._up_now = held and (self.lifted is None or self.lifted())
        for stage, seen in (("near", near), ("touched", touching > 0), ("held", held), ("lifted", self._up_now)):
            if seen and stage not in self._first:
                self._first[stage] = self._k
        self._k += 1

    def finish(self, success: bool) -> EpisodeStage:
        furthest = max(self._first, key=STAGES.index, default="far")
        lost = not success and "lifted" in self._first and not self._up_now  # (a success may end released)
        out = EpisodeStage(furthest, dict(self._first), lost)
        self._k, self._first, self._up_now = 0, {}, False
        return out


def count_failure_stages(episodes: Iterable[Mapping[str, Any]]) -> dict[str, int] | None:
    """Episode records (as dicts) -> how many failures stopped at each stage, how many were lost, and how
    many failed; None when no failure has a stage (none failed, or recorded before stages were)."""
    failed = [e for e in episodes if e["outcome"] != "success" and e.get("stage")]
    if not failed:
        return None
    counts = {st: sum(e["stage"] == st for e in failed) for st in STAGES}
    return counts | {"lost": sum(bool(e.get("lost")) for e in failed), "failed": len(failed)}
