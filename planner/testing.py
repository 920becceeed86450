"""Tiny scenarios and configs for tests and examples: episodes run in about a second."""

from __future__ import annotations

import textwrap
from pathlib import Path

from anatomap.planner.config import EpisodeConfig, MapConfig
from anatomap.planner.planning.registry import ENTRY_POINT_GROUP
from anatomap.planner.scenario import Scenario
from anatomap.planner.scenario.synthetic import SyntheticSpec, make_synthetic

__all__ = [
    "EXAMPLE_PLUGIN",
    "EXAMPLE_PLUGIN_METHOD",
    "TINY_SPEC",
    "install_example_plugin",
    "tiny_config",
    "tiny_scenario",
]

#: A 100 mm × 100 mm patch on a 25 × 25 grid with one or two tumors.
TINY_SPEC = SyntheticSpec(
    size_mm=100.0, grid=25, n_tumors=(1, 2), radius_mm=(6.0, 9.0), eval_spacing_mm=3.0
)


def tiny_scenario(seed: int = 0, layout: int = 0) -> Scenario:
    """A small synthetic scenario (625 vertices), id ``tiny-<seed>-<layout>``."""
    scn = make_synthetic(layout, seed=seed, spec=TINY_SPEC)
    return Scenario(
        id=f"tiny-{seed}-{layout}",
        workspace=scn.workspace,
        tumors=scn.tumors,
        truth=scn.truth,
        anatomy=scn.anatomy,
        meta={**scn.meta, "source": "synthetic-tiny"},
        surface=scn.surface,
    )


def tiny_config(**sections: dict) -> EpisodeConfig:
    """A coarse map (9 × 9 × 6 hinges, 4 mm lattice) so tiny episodes are fast."""
    cfg = EpisodeConfig(map=MapConfig(hinges=(9, 9, 6), lattice_mm=4.0))
    return cfg.replace(**sections) if sections else cfg


#: The example plugin distribution: its package and the method it registers.
EXAMPLE_PLUGIN = "anatomap_nearest_plugin"
EXAMPLE_PLUGIN_METHOD = "nearest-unsensed"

_EXAMPLE_PLUGIN_SOURCE = '''
"""A third-party planner: the nearest vertex whose cone still has unsensed tissue."""

import numpy as np
from scipy.sparse import csgraph

from anatomap.planner.planning.base import PlanContext, unwind


class NearestUnsensed:
    name = "nearest-unsensed"

    def __init__(self, config):
        self.replan_mm = config.planner.replan_mm

    def next_path(self, ctx: PlanContext, current: int):
        geo = ctx.geometry
        unsensed = np.asarray(geo.incidence @ (~ctx.observed).astype(float)).ravel()
        dist, pred = csgraph.dijkstra(
            geo.graph.matrix(geo.edge_lengths_mm),
            directed=True,
            indices=current,
            return_predecessors=True,
        )
        dist[(unsensed <= 0) | ~np.isfinite(dist)] = np.inf
        dist[current] = np.inf
        goal = int(np.argmin(dist))
        if not np.isfinite(dist[goal]):
            return [current], current
        return unwind(pred, current, goal), goal
'''


def install_example_plugin(site: Path) -> str:
    """Install a tiny distribution the way an installer leaves it in site-packages: the
    package and its ``.dist-info`` with METADATA and entry_points.txt, which
    ``importlib.metadata`` discovers on ``sys.path``. Put ``site`` on ``PYTHONPATH`` and
    the planner runs in ``anatomap evaluate --methods nearest-unsensed`` and REST jobs.
    Returns the method name."""
    pkg = site / EXAMPLE_PLUGIN
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(textwrap.dedent(_EXAMPLE_PLUGIN_SOURCE))
    info = site / f"{EXAMPLE_PLUGIN}-0.1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {EXAMPLE_PLUGIN}\nVersion: 0.1.0\nRequires-Dist: anatomap\n"
    )
    (info / "entry_points.txt").write_text(
        f"[{ENTRY_POINT_GROUP}]\n{EXAMPLE_PLUGIN_METHOD} = {EXAMPLE_PLUGIN}:NearestUnsensed\n"
    )
    (info / "RECORD").write_text("")
    (info / "top_level.txt").write_text(EXAMPLE_PLUGIN + "\n")
    return EXAMPLE_PLUGIN_METHOD
