"""The CT's lesions as objects: where each could be, and whether the probe has seen it.

The Hilbert map holds the CT prior as smooth pseudo-observations on its hinges. That
suits a large lesion, but a lesion of a few lattice points is below the map's
resolution, and once the probe has read healthy tissue beside a CT blob that the
registration error has moved, the map's smoothing erases the blob's unsensed remainder
with it. The lesion is then worth no more than any unexplored tissue, and it is found
only when a coverage sweep passes over it (issue 11: on ``phantoms-dev`` a 7 mm lesion
2–9 mm under the surface, shown by the CT, stayed unsensed for 95 cm of a 98 cm trial
whose oracle took 20 cm).

This register keeps each lesion the CT shows as an object, as a radiologist's lesion list
would:

- **Lesions.** The CT's lesion list (:attr:`~anatomap.planner.sensing.prior.CtPrior.
  lesion_centres_mm`): each lesion the CT shows, at its centroid ``c`` moved by the
  registration error, with its radius ``r``, read at the CT's own resolution (a lesion
  of 5–9 mm can have no lattice point left in the CT's occupancy once it is moved).
- **Where it could be.** Candidate centres: the query lattice points within
  ``2.5 σ + spacing`` of ``c`` (σ = ``prior.registration_sigma_mm``, the registration
  error the system is told to expect), weighted ``exp(−|x − c|² / 2σ²)`` and normalised.
  A candidate *covers* the lattice points within ``r`` of it (at least its own cell).
- **Existence.** ``prior.lesion_existence`` (e): the probability that a lesion the CT
  shows is there (below 1 for false blobs).
- **Update** (every iteration, from the probe's record only): a candidate is ruled out
  once at least ``refute_fraction`` (½) of the points it covers have been sensed and none
  of them reads tumor; the lesion is *found* (and leaves the register: the readings and
  the map take over) as soon as a point covered by a live candidate reads tumor.
  Bayes over the live candidates gives the lesion's probability of being at each point,
  ``q(x) = e · Σ_{live c covering x} w_c / (e · W_live + 1 − e)`` (W_live: the live
  candidates' weight), summed over the register's lesions (capped at 1).
  "Reads tumor" is the episode's ``positive`` record (the mean soft label of a point's
  looks above ½). Under the noisy sensor a missed tumor can therefore rule out the right
  candidate: the register counts readings, it does not weigh them by their likelihood
  (measured only with the noiseless sensor).

Planners see it only as a value per query point (``PlanContext.ct_lesion_value``): that
probability with each lesion counted as one of ``prior.lesion_reference_diameter_mm``
(:meth:`LesionRegister.probability` with a reference radius), since the detection
measure counts lesions alike, not by volume. The oracle and the detection measure never
see it. The register is brought up to the probe's record at every plan, so, like the
map, its state follows the sequence of plans (a replayed session replays it exactly).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.spatial import cKDTree

__all__ = ["LesionRegister"]

#: Candidate centres lie within this many σ of the CT centroid (plus one spacing).
SEARCH_SIGMAS = 2.5
#: A candidate covers the points within max(r, this many lattice spacings) of it.
COVER_CELLS = 0.87


@dataclass
class LesionRegister:
    """CT lesions as objects over the query lattice (see the module docstring).

    Attributes
    ----------
    centroids_mm : (L, 3) — each CT lesion's centroid.
    radii_mm : (L,) — equivalent radius of each.
    candidates : (C,) int64 — the query point of each candidate centre.
    lesion_of : (C,) int64 — lesion index of each candidate centre.
    weights : (C,) — each candidate's normalised weight within its lesion.
    covers : (C, Q) csr float — lattice points each candidate covers (1.0 entries).
    live : (C,) bool — candidates not ruled out.
    found : (L,) bool — lesions a reading has confirmed.
    existence : float — prior probability that a CT lesion is there.
    refute_fraction : float — sensed fraction of a candidate's points that rules it out.
    """

    centroids_mm: NDArray[np.float64]
    radii_mm: NDArray[np.float64]
    candidates: NDArray[np.int64]
    lesion_of: NDArray[np.int64]
    weights: NDArray[np.float64]
    covers: sparse.csr_matrix
    live: NDArray[np.bool_]
    found: NDArray[np.bool_]
    existence: float
    refute_fraction: float = 0.5
    #: (C,) the number of lattice points each candidate covers (fixed; from ``covers``).
    cover_size: NDArray[np.float64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.cover_size = np.asarray(self.covers.sum(axis=1), dtype=np.float64).ravel()

    @classmethod
    def from_lesions(
        cls,
        points_mm: NDArray[np.float64],
        spacing_mm: float,
        centres_mm: NDArray[np.float64],
        radii_mm: NDArray[np.float64],
        sigma_mm: float,
        existence: float,
        refute_fraction: float = 0.5,
        tree: cKDTree | None = None,
    ) -> LesionRegister:
        """The register of the CT's lesion list (centres and radii, mm) over the query
        points ``points_mm`` (Q, 3) of a lattice of ``spacing_mm`` (``tree``: a KD-tree
        over them, built here when not given)."""
        tree = cKDTree(points_mm) if tree is None else tree
        sigma = max(float(sigma_mm), 0.5 * spacing_mm)
        reach = SEARCH_SIGMAS * sigma + spacing_mm
        candidates, lesion_of, weights, rows, cols = [], [], [], [], []
        n_cand = 0
        for k, (c, r) in enumerate(zip(np.asarray(centres_mm), np.asarray(radii_mm), strict=True)):
            cand = np.asarray(tree.query_ball_point(c, reach), dtype=np.int64)
            if not len(cand):
                continue
            w = np.exp(-np.sum((points_mm[cand] - c) ** 2, axis=1) / (2.0 * sigma**2))
            # Every candidate covers at least its own cell (half a cell's diagonal).
            cover = max(float(r), COVER_CELLS * spacing_mm)
            for j, near in enumerate(tree.query_ball_point(points_mm[cand], cover)):
                rows.extend([n_cand + j] * len(near))
                cols.extend(near)
            candidates.append(cand)
            lesion_of.append(np.full(len(cand), k, dtype=np.int64))
            weights.append(w / w.sum())
            n_cand += len(cand)
        covers = sparse.csr_matrix(
            (np.ones(len(rows)), (np.asarray(rows, np.int64), np.asarray(cols, np.int64))),
            shape=(n_cand, len(points_mm)),
        )
        return cls(
            centroids_mm=np.asarray(centres_mm, dtype=np.float64).reshape(-1, 3),
            radii_mm=np.asarray(radii_mm, dtype=np.float64).reshape(-1),
            candidates=np.concatenate(candidates) if candidates else np.zeros(0, np.int64),
            lesion_of=np.concatenate(lesion_of) if lesion_of else np.zeros(0, np.int64),
            weights=np.concatenate(weights) if weights else np.zeros(0),
            covers=covers,
            live=np.ones(n_cand, dtype=bool),
            found=np.zeros(len(radii_mm), dtype=bool),
            existence=float(existence),
            refute_fraction=float(refute_fraction),
        )

    @property
    def n_lesions(self) -> int:
        return len(self.radii_mm)

    def update(self, observed: NDArray[np.bool_], positive: NDArray[np.bool_]) -> None:
        """Rule out candidates and confirm lesions from the probe's record: ``observed``
        (Q,) sensed lattice points, ``positive`` (Q,) those whose readings say tumor."""
        if not len(self.live):
            return
        seen = self.covers @ observed.astype(np.float64)
        hits = self.covers @ positive.astype(np.float64)
        confirmed = np.unique(self.lesion_of[self.live & (hits > 0)])
        self.found[confirmed] = True
        self.live &= ~((hits == 0) & (seen >= self.refute_fraction * self.cover_size))
        self.live &= ~self.found[self.lesion_of]

    def probability(self, reference_radius_mm: float | None = None) -> NDArray[np.float64]:
        """(Q,) the probability that a register lesion not yet found covers each point.

        With ``reference_radius_mm``, lesion k's share is multiplied by
        ``(reference_radius_mm / r_k)³``: a *value* that counts every lesion as much as a
        lesion of the reference size (the detection measure counts lesions alike, not by
        volume), no longer a probability (it can exceed 1).
        """
        q = self.covers.shape[1]
        if not self.live.any():
            return np.zeros(q)
        e = self.existence
        w_live = np.bincount(
            self.lesion_of, weights=self.weights * self.live, minlength=self.n_lesions
        )
        denom = e * w_live + (1.0 - e)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(denom > 0, e / denom, 0.0)
        if reference_radius_mm is not None:
            scale = scale * (reference_radius_mm / np.maximum(self.radii_mm, 1e-6)) ** 3
        cand = self.weights * self.live * scale[self.lesion_of]
        out = np.asarray(self.covers.T @ cand).ravel()
        return out if reference_radius_mm is not None else np.minimum(out, 1.0)
