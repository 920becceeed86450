"""A pre-operative CT prior: what a registered CT shows of the scenario's tumors.

The CT is the scenario's own truth seen through a registration and deformation error,
with the small lesions a CT can miss dropped and, optionally, false blobs added. All of
it is drawn per trial from the trial's seed (:func:`ct_prior`), on the world's query
lattice (mm):

1. **Displacement** ``u(x)`` (mm): a rigid offset ``t`` (random direction, length
   ``σ √rigid_fraction``) plus a smooth random field (64 random Fourier features of
   correlation length ``deformation_length_mm``), made zero-mean over the organ and
   scaled to RMS ``σ √(1 − rigid_fraction)`` there; the two parts are orthogonal over
   the organ, so the field's RMS over the organ's lattice is exactly
   ``σ = prior.registration_sigma_mm``.
2. **The CT's occupancy** at a lattice point ``x``: tumor when the truth is tumor at
   ``x − u(x)`` (the CT's tumors are the true ones moved by ``u``) and that tumor —
   the lesion of the nearest tumor point — is shown. A lesion of equivalent diameter
   below ``min_detectable_diameter_mm`` is dropped with probability
   ``small_lesion_miss``. ``false_lesions`` balls of diameter
   ``false_lesion_diameter_mm`` centred on random organ lattice points are added.
3. **Soft labels**: the occupancy blurred by a Gaussian of ``blur_mm`` (default: σ, the
   expected registration error; at least half a lattice spacing) is the CT's tumor
   probability b; on the lattice points where b exceeds ``min_probability`` (or exceeds
   both the base rate and ``relative_probability`` of the highest b within twice the blur,
   so that a lesion smaller than about twice the blur, whose blurred peak is under
   ``min_probability``, still shows) it enters the map as the
   soft label ``σ(logit b − logit ρ)`` (ρ = ``prior.base_rate``; :func:`soft_labels`),
   as pseudo-observations of weight ``prior.confidence``
   (:meth:`~anatomap.planner.episode.loop.Episode.apply_prior`). Tissue the CT shows
   as healthy gets no pseudo-observation: the map keeps its uninformed prior there,
   since a CT does miss small lesions.

4. **The lesion list** (:attr:`CtPrior.lesion_centres_mm`, ``lesion_radii_mm``): each
   shown lesion's centroid moved by the displacement there, with its radius, then the
   false blobs, at the CT's own resolution (not the lattice's), for the CT lesion
   register (:mod:`anatomap.planner.mapping.ct_lesions`).

Map-based planners see the prior through the map (and ``gain-lesion`` also through the
lesion register); the oracle (truth) and the detection measure do not see it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree

from anatomap.planner.config import PriorConfig
from anatomap.planner.geometry.cone import lattice_ball
from anatomap.planner.scenario import LABEL_TUMOR
from anatomap.planner.sensing.world import World

__all__ = ["CtPrior", "ct_prior", "displacement_field", "prior_rng", "soft_labels"]

#: Fourier features of the smooth deformation field.
_FEATURES = 64


@dataclass(frozen=True)
class CtPrior:
    """The CT prior of one trial, on the world's query lattice.

    Attributes
    ----------
    displacement_mm : (Q, 3) — the registration + deformation displacement u at each point.
    occupancy : (Q,) bool — where the CT shows tumor (moved, dropped, false blobs).
    probability : (Q,) float — the blurred occupancy: P(tumor) from the CT.
    soft_labels : (Q,) float — the map's labels of it (:func:`soft_labels`).
    rows : (R,) int64 — the lattice points that receive a pseudo-observation.
    shown : (L,) bool — per lesion (scenario tumor): whether the CT shows it.
    false_centres_mm : (F, 3) — centres of the false blobs.
    lesion_centres_mm : (K, 3) — the CT's lesion list: each shown lesion's centroid moved
        by the displacement there, then each false blob's centre.
    lesion_radii_mm : (K,) — their radii (half the equivalent diameter).
    """

    displacement_mm: NDArray[np.float64]
    occupancy: NDArray[np.bool_]
    probability: NDArray[np.float64]
    soft_labels: NDArray[np.float64]
    rows: NDArray[np.int64]
    shown: NDArray[np.bool_]
    false_centres_mm: NDArray[np.float64]
    lesion_centres_mm: NDArray[np.float64]
    lesion_radii_mm: NDArray[np.float64]


def prior_rng(seed: int) -> np.random.Generator:
    """The CT prior's RNG of the trial with ``seed`` (a stream of its own)."""
    return np.random.default_rng([int(seed), 0xC7])


def displacement_field(
    points_mm: NDArray[np.float64],
    sigma_mm: float,
    rigid_fraction: float,
    length_mm: float,
    rng: np.random.Generator,
) -> NDArray[np.float64]:
    """A rigid offset plus a smooth random field at ``points_mm`` (P, 3), with RMS
    ``sigma_mm`` over the points (see the module docstring). (P, 3) mm."""
    pts = np.asarray(points_mm, dtype=np.float64)
    out = np.zeros_like(pts)
    if sigma_mm <= 0 or not len(pts):
        return out
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    rigid = direction * sigma_mm * np.sqrt(rigid_fraction)
    omega = rng.normal(size=(_FEATURES, 3)) / length_mm
    phase = rng.uniform(0, 2 * np.pi, size=_FEATURES)
    amp = rng.normal(size=(_FEATURES, 3))
    smooth = np.cos(pts @ omega.T + phase) @ amp
    smooth -= smooth.mean(axis=0)
    rms = float(np.sqrt(np.mean(np.sum(smooth**2, axis=1))))
    target = sigma_mm * np.sqrt(1.0 - rigid_fraction)
    if rms > 0:
        smooth *= target / rms
    out[:] = rigid + smooth
    return out


def ct_prior(world: World, config: PriorConfig, rng: np.random.Generator) -> CtPrior:
    """The CT prior of ``world``'s scenario under ``config``, drawn from ``rng``."""
    q = world.query_points_mm
    scenario = world.scenario
    n_lesions = len(scenario.tumors)
    u = displacement_field(
        q,
        config.registration_sigma_mm,
        config.rigid_fraction,
        config.deformation_length_mm,
        rng,
    )
    small = np.array(
        [d < config.min_detectable_diameter_mm for d in world.lesion_diameters_mm], dtype=bool
    )
    dropped = small & (rng.random(n_lesions) < config.small_lesion_miss)
    shown = ~dropped
    source = q - u
    occupancy = np.zeros(len(q), dtype=bool)
    if n_lesions:
        tumor = scenario.truth.lookup(source) == LABEL_TUMOR
        lesion_of_point = np.concatenate(
            [np.full(sl.stop - sl.start, k) for k, sl in enumerate(world.lesion_slices)]
        )
        _, nearest = cKDTree(world.tumor_points_mm).query(source[tumor])
        occupancy[np.flatnonzero(tumor)] = shown[lesion_of_point[nearest]]
    n_false = config.false_lesions
    centres = q[rng.choice(len(q), size=n_false, replace=len(q) < n_false)] if n_false else None
    false_centres = np.zeros((0, 3)) if centres is None else centres
    if len(false_centres):
        d = np.linalg.norm(q[:, None, :] - false_centres[None, :, :], axis=2)
        occupancy |= np.any(d <= config.false_lesion_diameter_mm / 2.0, axis=1)
    sp = world.lattice.spacing_mm
    blur = config.registration_sigma_mm if config.blur_mm is None else config.blur_mm
    probability = _blur_on_lattice(world, occupancy, max(blur, 0.5 * sp))
    positive = probability > config.min_probability
    if config.relative_probability > 0.0:
        peak = _peak_on_lattice(world, probability, 2.0 * max(blur, 0.5 * sp))
        positive |= (probability > config.relative_probability * peak) & (
            probability > config.base_rate
        )
    labels = soft_labels(probability, config.base_rate)
    if config.negative_rate is None:
        rows = np.flatnonzero(positive)
    else:  # the CT's healthy tissue is less likely than unexplored tissue
        rows = np.arange(len(q))
        negative = soft_labels(np.array([config.negative_rate]), config.base_rate)[0]
        labels[~positive] = negative
    true_centres = np.asarray(world.lesion_centroids_mm, dtype=np.float64).reshape(-1, 3)
    moved = np.zeros((0, 3))
    if len(true_centres):
        _, near = world.query_tree.query(true_centres)
        moved = true_centres + u[near]
    radii = 0.5 * np.asarray(world.lesion_diameters_mm, dtype=np.float64)
    lesion_centres = np.concatenate([moved[shown], false_centres.reshape(-1, 3)])
    lesion_radii = np.concatenate(
        [radii[shown], np.full(len(false_centres), 0.5 * config.false_lesion_diameter_mm)]
    )
    return CtPrior(
        u, occupancy, probability, labels, rows, shown, false_centres, lesion_centres, lesion_radii
    )


def _blur_on_lattice(world: World, values: NDArray[np.bool_], sigma_mm: float) -> NDArray:
    """A Gaussian blur (σ mm) of per-point ``values`` over the world lattice (points
    outside the query lattice count as 0), read back at the query points."""
    sigma = sigma_mm / world.lattice.spacing_mm
    blurred = world.lattice.filter_points(
        values.astype(np.float64), lambda g: ndimage.gaussian_filter(g, sigma, mode="constant")
    )
    return np.clip(blurred, 0.0, 1.0)


def _peak_on_lattice(world: World, values: NDArray[np.float64], radius_mm: float) -> NDArray:
    """The highest of per-point ``values`` within ``radius_mm`` (a ball of whole cells on
    the world lattice; points outside the query lattice count as 0), read back at the
    query points."""
    ball = lattice_ball(max(1, int(radius_mm / world.lattice.spacing_mm)))
    return world.lattice.filter_points(
        values, lambda g: ndimage.maximum_filter(g, footprint=ball, mode="constant")
    )


def soft_labels(probability: NDArray[np.float64], base_rate: float) -> NDArray[np.float64]:
    """The map's soft labels of CT tumor probabilities ``probability``: the CT's odds
    against the base rate ρ, ``y = σ(logit b − logit ρ)``. The map's uninformed 1:1 prior
    stands for unexplored tissue at the base rate (as gain-rate's calibration reads it),
    so b = ρ gives ½ (no information), b ≫ ρ a label near 1 and b < ρ one below ½. Over a
    map with its own prior π (``map.prior_mean``), :meth:`Episode.apply_prior
    <anatomap.planner.episode.loop.Episode.apply_prior>` puts these odds on π's."""
    b = np.clip(probability, 1e-6, 1.0 - 1e-3)
    logit = np.log(b / (1.0 - b)) - np.log(base_rate / (1.0 - base_rate))
    return np.asarray(1.0 / (1.0 + np.exp(-logit)), dtype=np.float64)
