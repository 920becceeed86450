"""One planning iteration of every method on the same map state (the paper's Fig. 3)."""

from __future__ import annotations

from typing import Any

import numpy as np

from planner.config import EpisodeConfig
from planner.episode import _Episode
from planner.methods import make_planner
from planner.scenario import Scenario
from planner.world import build_world

__all__ = ["planning_snapshot"]


def planning_snapshot(
    scenario: Scenario,
    methods: list[str],
    *,
    config: EpisodeConfig | None = None,
    start_vertex: int = 0,
    warmup_iterations: int = 3,
) -> dict[str, Any]:
    """One planning iteration of each method on the same map (the paper's Fig. 3).

    ``ours`` runs ``warmup_iterations`` iterations from ``start_vertex``; then, on that
    map, every method plans from the probe's vertex. Returns the vertex values ``g``,
    the current vertex, the shared goal and each method's planned path.
    """
    config = config or EpisodeConfig()
    world = build_world(scenario, config)
    ep = _Episode(world, config, int(start_vertex))
    ep.sense(world.positions_mm[start_vertex][None], world.normals[start_vertex][None], np.zeros(1))
    ours = make_planner("ours")
    for _ in range(warmup_iterations):
        ep.update_map()
        ep.evaluate_ei()
        ctx = ep.context()
        path, _ = ours.next_path(ctx, ep.current)
        if len(path) < 2:
            break
        _, met = ep.execute(path, config.planner.replan_mm)
        if met:
            break
    ep.update_map()
    ep.evaluate_ei()
    ctx = ep.context()
    paths: dict[str, list[int]] = {}
    goals: dict[str, int] = {}
    for m in methods:
        paths[m], goals[m] = make_planner(m).next_path(ctx, ep.current)
    return {
        "g": ep.g.copy(),
        "current": ep.current,
        "goals": goals,
        "paths": paths,
        "travelled": list(ep.path),
    }
