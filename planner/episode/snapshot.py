"""One planning iteration of every method on the same map state (the paper's Fig. 3)."""

from __future__ import annotations

from typing import Any

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.episode.loop import Episode
from anatomap.planner.planning import make_planner
from anatomap.planner.scenario import Scenario
from anatomap.planner.sensing.world import build_world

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
    ep = Episode(world, config, make_planner("ours", config), int(start_vertex))
    ep.sense_start()
    for _ in range(warmup_iterations):
        if ep.done:
            break
        ep.step()
    ep.update_map()
    ep.evaluate_ei()
    ep.hideable = None  # measured before this update: let planners that need it measure it
    ctx = ep.context()
    paths: dict[str, list[int]] = {}
    goals: dict[str, int] = {}
    for m in methods:
        planner = make_planner(m, config)
        ep.offer_truth(planner)
        paths[m], goals[m] = planner.next_path(ctx, ep.current)
    return {
        "g": ep.g.copy(),
        "current": ep.current,
        "goals": goals,
        "paths": paths,
        "travelled": list(ep.path),
    }
