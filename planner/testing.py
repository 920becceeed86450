"""Tiny scenarios and configs for tests and examples: episodes run in about a second."""

from __future__ import annotations

from anatomap.planner.config import EpisodeConfig, MapConfig
from anatomap.planner.scenario import Scenario
from anatomap.planner.scenario.synthetic import SyntheticSpec, make_synthetic

__all__ = ["TINY_SPEC", "tiny_config", "tiny_scenario"]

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
