"""Small geometric helpers shared by the synthetic generator and the pipeline."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from anatomap.planner.geometry.cone import Cone

__all__ = ["in_reach", "knn_normals", "lattice_points"]


def knn_normals(
    points_mm: NDArray[np.floating], inward_hint: NDArray[np.floating], *, k: int = 10
) -> NDArray[np.float64]:
    """Unit normals from a plane fit to each point's ``k`` nearest neighbours.

    The paper's choice: the normal is perpendicular to the least-squares tangent plane
    through the ``k`` nearest neighbours (the point itself included). The sign is chosen
    so the normal points along ``inward_hint``.

    Parameters
    ----------
    points_mm : (N, 3) float
    inward_hint : (N, 3) or (3,) float
        Any vector per point with a positive component into the organ.
    k : int
        Neighbourhood size (default 10, as in the paper).

    Returns
    -------
    (N, 3) float64 unit normals, oriented into the organ.
    """
    pts = np.asarray(points_mm, dtype=np.float64)
    k = min(k, len(pts))
    _, nn = cKDTree(pts).query(pts, k=k)
    nbrs = pts[nn]  # (N, k, 3)
    centred = nbrs - nbrs.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred)
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]  # eigenvector of the smallest eigenvalue
    hint = np.broadcast_to(np.asarray(inward_hint, dtype=np.float64), pts.shape)
    flip = np.einsum("ij,ij->i", normals, hint) < 0
    normals[flip] *= -1.0
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return normals


def lattice_points(
    box_min_mm: NDArray[np.floating], box_max_mm: NDArray[np.floating], spacing_mm: float
) -> NDArray[np.float64]:
    """Regular lattice filling the box, cell-centred (offset by half a spacing)."""
    axes = [
        np.arange(lo + spacing_mm / 2, hi, spacing_mm)
        for lo, hi in zip(box_min_mm, box_max_mm, strict=True)
    ]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grid], axis=1)


def in_reach(
    points_mm: NDArray[np.floating],
    apexes_mm: NDArray[np.floating],
    axes: NDArray[np.floating],
    cone: Cone,
) -> NDArray[np.bool_]:
    """True for points inside the cone of at least one pose (the sensor's reach).

    Exact. Neighbouring cones overlap almost entirely, so a sparse subset of poses is
    tested first and only the points it leaves out are tested against every pose.
    """
    pts = np.asarray(points_mm, dtype=np.float64)
    apexes = np.asarray(apexes_mm, dtype=np.float64)
    axes = np.asarray(axes, dtype=np.float64)
    out = np.zeros(len(pts), dtype=bool)
    if len(pts) == 0:
        return out
    subset = np.arange(0, len(apexes), 9)
    inc = cone.incidence(apexes[subset], axes[subset], pts)
    out[np.asarray(inc.sum(axis=0)).ravel() > 0] = True
    rest = np.flatnonzero(~out)
    if len(rest):
        inc = cone.incidence(apexes, axes, pts[rest])
        out[rest[np.asarray(inc.sum(axis=0)).ravel() > 0]] = True
    return out
