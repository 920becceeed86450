"""Tumors: connected components of label 2, their volumes and seeded interior points."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from nibabel.affines import apply_affine
from numpy.typing import NDArray
from scipy import ndimage

from anatomap.planner.scenario import LABEL_TUMOR

__all__ = ["TumorComponents", "sample_points", "tumor_components"]


@dataclass(frozen=True, eq=False)
class TumorComponents:
    """Tumor components of a label volume, cropped to their bounding box.

    Attributes
    ----------
    ids : (I, J, K) int32
        Component id (1..n) per voxel of the crop, 0 elsewhere; skipped (too small)
        components are already 0.
    offset : (3,) int64
        Voxel index of ``ids[0, 0, 0]`` in the full image.
    kept : list of int
        Ids of the kept components, largest first.
    volume_mm3 : dict of int → float
        Volume of every component (kept or not): voxel count × voxel volume.
    skipped : list of dict
        Components under the minimum volume (id, volume_mm3, centroid_mm).
    """

    ids: NDArray[np.int32]
    offset: NDArray[np.int64]
    kept: list[int]
    volume_mm3: dict[int, float]
    skipped: list[dict[str, Any]] = field(default_factory=list)

    def voxels(self, comp: int) -> NDArray[np.int64]:
        """(N, 3) full-image voxel indices of component ``comp``."""
        return np.argwhere(self.ids == comp).astype(np.int64) + self.offset

    def centroid_mm(self, comp: int, affine: NDArray[np.floating]) -> NDArray[np.float64]:
        return np.asarray(apply_affine(affine, self.voxels(comp).mean(axis=0)))


def tumor_components(
    labels: NDArray[np.integer],
    affine: NDArray[np.floating],
    *,
    min_volume_mm3: float = 20.0,
) -> TumorComponents:
    """Connected components (26-connected) of ``labels == 2``.

    Parameters
    ----------
    labels : (X, Y, Z) uint8
    affine : (4, 4) float — voxel → world RAS+ mm.
    min_volume_mm3 : float
        Components smaller than this are recorded in ``skipped`` and dropped.
    """
    tumor = labels == LABEL_TUMOR
    if not tumor.any():
        return TumorComponents(np.zeros((1, 1, 1), np.int32), np.zeros(3, np.int64), [], {})
    nz = [np.flatnonzero(tumor.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    lo = np.array([n[0] for n in nz], dtype=np.int64)
    hi = np.array([n[-1] + 1 for n in nz], dtype=np.int64)
    crop = tumor[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    ids, n = ndimage.label(crop, structure=np.ones((3, 3, 3), dtype=bool))
    ids = ids.astype(np.int32)
    voxel_mm3 = float(abs(np.linalg.det(np.asarray(affine)[:3, :3])))
    counts = np.bincount(ids.ravel(), minlength=n + 1)
    volume = {c: float(counts[c]) * voxel_mm3 for c in range(1, n + 1)}
    small = [c for c in range(1, n + 1) if volume[c] < min_volume_mm3]
    skipped = []
    if small:
        centroids = ndimage.center_of_mass(crop, ids, small)
        for c, ctr in zip(small, centroids, strict=True):
            world = apply_affine(affine, np.asarray(ctr) + lo)
            skipped.append(
                {
                    "component": c,
                    "volume_mm3": volume[c],
                    "centroid_mm": np.round(world, 3).tolist(),
                    "reason": f"volume under {min_volume_mm3} mm3",
                }
            )
        ids[np.isin(ids, small)] = 0
    kept = sorted((c for c in range(1, n + 1) if c not in set(small)), key=lambda c: -volume[c])
    return TumorComponents(ids, lo, kept, volume, skipped)


def sample_points(
    voxels_ijk: NDArray[np.integer],
    affine: NDArray[np.floating],
    n_points: int,
    *,
    seed: int | np.random.Generator,
    accept: Callable[[NDArray[np.float64]], NDArray[np.bool_]] | None = None,
    max_rounds: int = 100,
) -> NDArray[np.float64]:
    """``n_points`` points uniformly inside a set of voxels (one tumor component).

    A random voxel is drawn (all voxels have the same volume), then a uniform offset
    strictly inside it, so every point lies in the component. ``accept`` (optional)
    rejects points, e.g. those a resampled ground truth does not label as tumor.

    Parameters
    ----------
    voxels_ijk : (N, 3) int — voxel indices of the component.
    affine : (4, 4) float — voxel → world RAS+ mm.
    n_points : int
    seed : int or Generator
    accept : callable (P, 3) world mm → (P,) bool, optional
    max_rounds : int — rejection rounds before giving up.

    Returns
    -------
    (n_points, 3) float64 world RAS+ mm.

    Raises
    ------
    ValueError
        When the component is empty or ``accept`` leaves too few points.
    """
    rng = np.random.default_rng(seed)
    vox = np.asarray(voxels_ijk)
    if len(vox) == 0:
        raise ValueError("the component has no voxels")
    out: list[NDArray[np.float64]] = []
    have = 0
    for _ in range(max_rounds):
        pick = vox[rng.integers(len(vox), size=n_points)]
        ijk = pick + rng.uniform(-0.499, 0.499, size=(n_points, 3))
        pts = np.asarray(apply_affine(affine, ijk), dtype=np.float64)
        if accept is not None:
            pts = pts[accept(pts)]
        out.append(pts)
        have += len(pts)
        if have >= n_points:
            return np.concatenate(out)[:n_points]
    raise ValueError(f"only {have} of {n_points} points passed the acceptance test")
