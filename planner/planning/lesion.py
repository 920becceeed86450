"""``gain-lesion``: information per distance that counts the sensor's tumor readings.

Diagnosis (issue 10, phantoms suite): the long trials of every map-based planner are
the ones with a small lesion (6–9 mm, a handful of 4 mm lattice points). The paper's
metric weighs each tumor alike (500 points each, so a small lesion is half of a
two-tumor target), but the Hilbert map, at its hinge spacing of 5–14 mm, cannot
represent such a lesion: on phantom ``lits-5`` a lesion whose four lattice points had
all been read as tumor still had occupancy 0.02–0.10, and the unsensed tissue around it
0.03. The information-rate planners value unsensed tissue by that occupancy, so they
walk away from a found lesion's unsensed rest, and come back to it only when
everything else is covered.

This planner is :class:`~anatomap.planner.planning.informed.GainLookahead` with one
change to the weights: an unsensed lattice point within ``evidence_radius_mm`` of a
point whose readings say tumor (:attr:`PlanContext.positive`: the mean soft label of
its looks exceeds ½) is valued as tumor with probability at least
``evidence_probability``. The readings are the sensor's own record (no ground truth);
with a noisy sensor a point needs more tumor than healthy evidence in its looks.
Optionally (``floor``), no unsensed point is valued below the base rate.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from anatomap.planner.config import EpisodeConfig, GainLesionConfig
from anatomap.planner.mapping.information import calibrate
from anatomap.planner.planning.base import PlanContext
from anatomap.planner.planning.informed import GainLookahead
from anatomap.planner.sensing.world import SensingGeometry
from anatomap.planner.stopping import dilate_points

__all__ = ["GainLesion", "lesion_factors"]


class GainLesion(GainLookahead):
    """See the module docstring; tunables in ``methods.gain_lesion``
    (:class:`~anatomap.planner.config.GainLesionConfig`)."""

    name = "gain-lesion"
    settings: GainLesionConfig

    def _settings(self, config: EpisodeConfig) -> GainLesionConfig:
        return config.methods.gain_lesion

    def __init__(self, config: EpisodeConfig) -> None:
        super().__init__(config)
        self._scarce: tuple[SensingGeometry, NDArray[np.float64]] | None = None

    def near_evidence(self, ctx: PlanContext) -> NDArray[np.bool_]:
        """(Q,) bool: lattice points within ``evidence_radius_mm`` of a point whose
        readings say tumor (none when the caller tracks no readings)."""
        r = self.settings.evidence_radius_mm
        if ctx.positive is None or r <= 0 or not ctx.positive.any():
            return np.zeros(len(ctx.observed), dtype=bool)
        return dilate_points(ctx.geometry, ctx.positive, r)

    def weights(self, ctx: PlanContext) -> NDArray[np.float64]:
        s = self.settings
        vq = ctx.config.map.lattice_mm**3
        mu = calibrate(ctx.occupancy, s.base_rate)
        if s.floor:
            mu = np.maximum(mu, s.base_rate)
        near = self.near_evidence(ctx)
        mu[near] = np.maximum(mu[near], s.evidence_probability)
        if s.lesion_volume_mm3 > 0:
            mu *= lesion_factors(ctx, near | (mu > 0.5), s.lesion_volume_mm3)
        if s.visibility_exponent > 0:
            mu *= self._scarcity(ctx.geometry)
        return np.where(ctx.observed, 0.0, mu * vq)

    def _scarcity(self, geometry: SensingGeometry) -> NDArray[np.float64]:
        """(median cone count / cone count)^a per lattice point (cached per geometry)."""
        if self._scarce is None or self._scarce[0] is not geometry:
            counts = np.diff(geometry.incidence_csc.indptr).astype(np.float64)
            counts = np.maximum(counts, 1.0)
            a = self.settings.visibility_exponent
            self._scarce = (geometry, (float(np.median(counts)) / counts) ** a)
        return self._scarce[1]


def lesion_factors(
    ctx: PlanContext, evidence: NDArray[np.bool_], lesion_volume_mm3: float
) -> NDArray[np.float64]:
    """Per lattice point: ``max(1, lesion_volume_mm3 / V)`` inside a connected region
    of ``evidence`` (26-connected on the lattice grid) of volume ``V``, 1 elsewhere."""
    out = np.ones(len(evidence))
    if not evidence.any():
        return out
    ids = ctx.geometry.lattice.ids
    valid = ids >= 0
    grid = np.zeros(ids.shape, dtype=bool)
    grid[valid] = evidence[ids[valid]]
    labels, n = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
    if n == 0:
        return out
    vq = ctx.config.map.lattice_mm**3
    sizes = np.bincount(labels.ravel(), minlength=n + 1).astype(np.float64) * vq
    factor = np.maximum(1.0, lesion_volume_mm3 / np.maximum(sizes, vq))
    factor[0] = 1.0
    out[ids[valid]] = factor[labels[valid]]
    return out
