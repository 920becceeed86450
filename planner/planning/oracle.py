"""The oracle: a planner that knows the tumors (the near-limit reference).

It is the only built-in planner that reads the ground truth, and it does so through its
own channel: it declares ``uses_truth = True``, and the episode hands it a
:class:`~anatomap.planner.planning.base.GroundTruth` through :meth:`Oracle.bind_truth`.
Its :class:`~anatomap.planner.planning.base.PlanContext` carries no truth, as every
planner's.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.planning.base import (
    GoalPlanner,
    GroundTruth,
    PlanContext,
    gain_per_distance,
    unwind,
)

__all__ = ["Oracle"]


class Oracle(GoalPlanner):
    """Knows the tumors: greedy cover of the undetected tumor points by vertex cones.

    Each step picks the vertex maximising ``newly covered points / (path length + c)``
    (``c`` = ``methods.oracle.offset_mm``, 10 mm, so near-zero distances do not
    dominate), walks the shortest surface path to it (sensing on the way) and repeats,
    replanning every ``planner.replan_mm``. Not a proven lower bound: a strong,
    ground-truth-informed reference the map-based planners are judged against.
    """

    name = "oracle"
    uses_truth = True

    def __init__(self, config: EpisodeConfig) -> None:
        super().__init__(config)
        self.settings = config.methods.oracle
        self._truth: GroundTruth | None = None

    def bind_truth(self, truth: GroundTruth) -> None:
        """Receive the episode's ground truth (called once, before the first plan)."""
        self._truth = truth

    def gain(self, ctx: PlanContext) -> NDArray[np.float64] | None:
        """(N,) the undetected reachable tumor points in each vertex's cone; None when
        none is left."""
        truth = self._truth
        if truth is None:
            raise RuntimeError("the oracle needs the ground truth: call bind_truth first")
        undetected = truth.tumor_reachable & ~truth.detected
        if not undetected.any():
            return None
        return np.asarray(truth.tumor_incidence[:, undetected].sum(axis=1)).ravel()

    def next_path(self, ctx: PlanContext, current: int) -> tuple[list[int], int]:
        gain = self.gain(ctx)
        if gain is None:
            return [current], current
        score, pred = gain_per_distance(ctx.geometry, gain, current, self.settings.offset_mm)
        goal = int(np.argmax(score))
        if score[goal] <= 0:
            return [current], current
        return unwind(pred, current, goal), goal
