"""``gain-lesion``: information per distance that trusts the sensor over the smooth map.

Diagnosis (issue 10): why the gain-* planners lose on some phantoms. Their long trials
are the ones with a small lesion (5–9 mm: a handful of 4 mm lattice points). The
paper's metric weighs every tumor alike (500 points each, so a small lesion is half of
a two-tumor target), but the Hilbert map, at its hinge spacing of 5–14 mm on the
phantoms' boxes, cannot represent such a lesion: on phantom ``lits-5`` a lesion whose
four lattice points had all been read as tumor still had occupancy 0.02–0.10, and the
unsensed tissue around it 0.01–0.03. The information-rate planners value an unsensed
point by that occupancy, recalibrated to the base rate ρ = 1 %, i.e. about 10⁻⁴ next
to sensed healthy tissue against 10⁻² for tissue far from any look. So they leave
pockets beside every swath and do not finish a lesion whose readings they have seen;
both are swept only when nothing else is left, at the end of a long trial. On
``phantoms-dev`` (development seed 11) ``gain-rate`` averages 89 cm on the 8 phantoms
with a lesion under 10 mm and 30 cm on the 4 without; its four longest phantoms (5.5–15×
the oracle) all have one. Workspace shape does not explain it (every phantom's workspace
is a grid of 3300–3600 poses), nor does the replanning distance (10–30 mm among the
gain-* planners, which all lose there).

The planner is :class:`~anatomap.planner.planning.informed.GainLookahead` with the
map's value of unsensed tissue corrected in two ways, from the sensor's own record
(no ground truth), and a map of its own:

- **Readings.** An unsensed lattice point within ``evidence_radius_mm`` (8 mm) of a
  point whose readings say tumor (:attr:`PlanContext.positive`: the mean soft label of
  its looks exceeds ½; with a noisy sensor that takes more tumor than healthy looks) is
  worth at least ``evidence_probability`` (½) of tumor: the rest of a found lesion.
- **Floor** (``floor``). An unsensed point is worth at least the base rate ρ, as if no
  neighbour had been seen: the map's smoothing cannot rule out a lesion smaller than its
  length scale, so sensed healthy tissue next door is no evidence that it is healthy.
  ``hideable`` applies the floor only where a whole untouched tumor of
  ``stop.min_tumor_radius_mm`` could hide.

- **Map prior** (``map_prior_mean``, −1). Tumor is rare, so the planner's map gives
  every weight a prior mean of −1 (``map.prior_mean``; the paper and every other method:
  0), and unsensed tissue starts near 0.15 instead of ½. The map's extrapolation into
  tissue nobody sensed then no longer rates healthy tissue as tumor (the AUPRC it lost
  at its shorter stop, issue 10). The weights above read the map's odds against that
  prior (:attr:`PlanContext.map_prior`, :func:`calibrate`), so unexplored tissue is
  still worth ρ. With a noisy sensor ``noisy_map_prior_mean`` (null: the run's, ½)
  replaces it: the E-step weighs each noisy reading by the map's odds, and against a
  rare-tumor prior missed echoes erased small lesions (found 79 % against 95 % on
  ``synthetic-dev``).

- **CT lesions** (with a CT prior and ``prior.lesion_register``, the default then): an
  unsensed point is worth at least its value to the CT's lesions not yet found
  (:attr:`PlanContext.ct_lesion_value`, see
  :mod:`anatomap.planner.mapping.ct_lesions`).
- **Found lesions counted alike** (``found_lesion_diameter_mm``; off by default). The
  detection measure gives every tumor the same number of points, whatever its size, so
  the unsensed rest of a 6 mm lesion is worth as much to it as the rest of a 30 mm one,
  and weighting tissue by volume leaves a small lesion's last points for the end of the
  trial (issue 11: in a prototype's run with a CT at σ = 0, a 5.5 mm lesion on
  ``phantoms-dev`` lits-11 kept 137 unsensed points, seen from a median of 5 poses).
  When set, the tumor readings are grouped into lesions (26-neighbours on the lattice)
  and the points near each lesion's readings (the evidence above) are weighted by
  ``min(found_lesion_max_scale, V_ref / V_read)``: ``V_ref`` the volume of a ball of
  that diameter, ``V_read`` the lesion's readings × the lattice volume. With the CT
  prior and 20 mm, on ``phantoms-dev``: 0.90× [0.80, 0.98] as long (52 wins, 36 losses);
  a cap of 30 was no better, a cap of 10, a 30 mm reference and narrowing the weighted
  rest to 4 or 5.7 mm were worse. On the held-out suites it did not carry over to the
  phantoms (``phantoms`` 1.15× [1.02, 1.33], ``phantoms-large`` 1.03× [0.96, 1.12])
  though it did to ``synthetic-large`` (0.91× [0.88, 0.94]), so it is not the default.
  Without a prior it was neutral (1.01× on ``phantoms-dev``, 1.02× on ``synthetic-dev``)
  and with the noisy sensor 1.45× longer (cap 30 for both; single false echoes count as
  whole lesions).

Two further weights were measured and are off by default: ``visibility_exponent``
(tissue that few cones see counts more) and ``map_positive_probability`` (unsensed
tissue the map rates above ½ is worth at least this; 0.5 made the path 0.876× [0.781,
0.958] on ``phantoms-dev`` and 0.999× [0.936, 1.065] on ``synthetic-dev`` without a
prior, but 1.136× [1.007, 1.275] with the CT prior and the register, whose CT blobs it
then sweeps).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree

from anatomap.planner.config import EpisodeConfig, GainLesionConfig, MapConfig
from anatomap.planner.mapping.information import calibrate
from anatomap.planner.planning.base import PlanContext
from anatomap.planner.planning.informed import (
    GainLookahead,
    context_hideable,
    hideable_weights,
)
from anatomap.planner.sensing.world import SensingGeometry
from anatomap.planner.stopping import dilate_points

__all__ = ["GainLesion"]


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
        self._noisy = config.sensor.noisy

    def map_config(self, base: MapConfig) -> MapConfig:
        """The run's map settings with ``map_prior_mean`` when set, or with a noisy
        sensor ``noisy_map_prior_mean`` (a
        :class:`~anatomap.planner.planning.base.MapPriorPlanner`)."""
        s = self.settings
        m = s.noisy_map_prior_mean if self._noisy else s.map_prior_mean
        return base if m is None else base.model_copy(update={"prior_mean": m})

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
        mu = calibrate(ctx.occupancy, s.base_rate, ctx.map_prior)
        if s.floor == "all":
            mu = np.maximum(mu, s.base_rate)
        elif s.floor == "hideable":
            hide = context_hideable(ctx)
            mu[hide] = np.maximum(mu[hide], s.base_rate)
        if s.map_positive_probability > 0:
            hi = ctx.occupancy > 0.5
            mu[hi] = np.maximum(mu[hi], s.map_positive_probability)
        if ctx.ct_lesion_value is not None:
            mu = np.maximum(mu, ctx.ct_lesion_value)
        near = self.near_evidence(ctx)
        mu[near] = np.maximum(mu[near], s.evidence_probability)
        if s.found_lesion_diameter_mm is not None:
            rest = near & ~ctx.observed
            if rest.any():
                mu[rest] *= self.found_lesion_scale(ctx, rest, s.found_lesion_diameter_mm)
        if s.visibility_exponent > 0:
            mu *= self._scarcity(ctx.geometry)
        w = np.where(ctx.observed, 0.0, mu * vq)
        if s.hideable:  # as gain-lookahead's option: only tissue that can hide a tumor
            return hideable_weights(ctx, w, s.evidence, s.base_rate)
        return w

    def found_lesion_scale(
        self, ctx: PlanContext, rest: NDArray[np.bool_], diameter_mm: float
    ) -> NDArray[np.float64]:
        """Per point of ``rest`` (unsensed points near tumor readings, so ``ctx.positive``
        has some): the factor that values the rest of the found lesion whose reading is
        nearest as the rest of one of ``diameter_mm``, ``min(found_lesion_max_scale, V_ref
        / V_read)`` (see the module docstring). The lesions are the readings' connected
        components on the lattice grid (26-neighbours)."""
        assert ctx.positive is not None
        lattice = ctx.geometry.lattice
        label = lattice.filter_points(
            ctx.positive, lambda grid: ndimage.label(grid, structure=np.ones((3, 3, 3)))[0]
        )
        ids = np.flatnonzero(ctx.positive)
        v_read = np.bincount(label[ids])[1:].astype(np.float64) * lattice.spacing_mm**3
        scale = np.clip(
            math.pi / 6.0 * diameter_mm**3 / v_read, 1.0, self.settings.found_lesion_max_scale
        )
        points = ctx.geometry.query_points_mm
        _, nearest = cKDTree(points[ids]).query(points[rest])
        return np.asarray(scale[label[ids[nearest]] - 1], dtype=np.float64)

    def _scarcity(self, geometry: SensingGeometry) -> NDArray[np.float64]:
        """(median cone count / cone count)^a per lattice point (cached per geometry)."""
        if self._scarce is None or self._scarce[0] is not geometry:
            counts = np.diff(geometry.incidence_csc.indptr).astype(np.float64)
            counts = np.maximum(counts, 1.0)
            a = self.settings.visibility_exponent
            self._scarce = (geometry, (float(np.median(counts)) / counts) ** a)
        return self._scarce[1]
