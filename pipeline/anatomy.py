"""The anatomy region under the workspace: truth resampling, reach box, evaluation points.

The ground truth is resampled (nearest neighbour) onto a world-aligned grid of
``truth_spacing_mm`` voxels, so :meth:`anatomap.planner.scenario.LabelVolume.lookup` works in
world millimetres whatever the original orientation and anisotropy.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from anatomap.planner.geometry.cone import Cone
from anatomap.planner.geometry.points import in_reach, lattice_points
from anatomap.planner.scenario import LABEL_ORGAN, LABEL_TUMOR, Anatomy, LabelVolume, Workspace

__all__ = ["crop_truth", "evaluation_region", "reach_bounds", "resample_nearest"]

_TIE_BREAK_MM = np.array([1.1e-4, 1.3e-4, 1.7e-4])


def resample_nearest(
    volumes: list[NDArray[np.generic]],
    offset: NDArray[np.integer],
    affine: NDArray[np.floating],
    box_min_mm: NDArray[np.floating],
    box_max_mm: NDArray[np.floating],
    spacing_mm: float,
) -> tuple[list[NDArray[np.generic]], NDArray[np.float64]]:
    """Resample voxel arrays onto a world-aligned grid covering the box.

    Parameters
    ----------
    volumes : list of (I, J, K) arrays
        Arrays on one grid whose element ``[0, 0, 0]`` is image voxel ``offset``.
    offset : (3,) int
    affine : (4, 4) float — the image's voxel → world RAS+ mm.
    box_min_mm, box_max_mm : (3,) float — world box to cover (the grid starts at the
        multiple of ``spacing_mm`` at or below ``box_min_mm``).
    spacing_mm : float — output voxel size.

    Returns
    -------
    resampled : list of (X, Y, Z) arrays (same dtypes; 0 outside the inputs)
    affine_out : (4, 4) float64 — diagonal, voxel centres at ``box_min + k · spacing``.
    """
    # Anchor the grid at whole multiples of the spacing (world-fixed, not data-fixed).
    box_min = np.floor(np.asarray(box_min_mm, dtype=np.float64) / spacing_mm) * spacing_mm
    shape = tuple(
        int(np.ceil((hi - lo) / spacing_mm)) + 1
        for lo, hi in zip(box_min, np.asarray(box_max_mm, dtype=np.float64), strict=True)
    )
    out_affine = np.diag([spacing_mm, spacing_mm, spacing_mm, 1.0])
    out_affine[:3, 3] = box_min
    inv = np.linalg.inv(np.asarray(affine, dtype=np.float64))
    m = inv[:3, :3] @ out_affine[:3, :3]  # output index → input index (linear part)
    # Sample a hair off the voxel centres (in world) so that ties between two input
    # voxels resolve to the same world voxel whatever the input's axis directions.
    t = inv[:3, :3] @ (out_affine[:3, 3] + _TIE_BREAK_MM) + inv[:3, 3]
    off = np.asarray(offset, dtype=np.int64)[:, None, None]
    src_shape = np.array(volumes[0].shape)
    outs = [np.zeros(shape, dtype=v.dtype) for v in volumes]
    jj, kk = np.meshgrid(np.arange(shape[1]), np.arange(shape[2]), indexing="ij")
    base = m[:, 1, None, None] * jj + m[:, 2, None, None] * kk + t[:, None, None]
    for i in range(shape[0]):
        # Round in the image's own index space (as LabelVolume.lookup does), then shift.
        src = np.rint(base + m[:, 0, None, None] * i).astype(np.int64) - off
        ok = np.all((src >= 0) & (src < src_shape[:, None, None]), axis=0)
        if not ok.any():
            continue
        a, b, c = src[0][ok], src[1][ok], src[2][ok]
        for vin, vout in zip(volumes, outs, strict=True):
            vout[i][ok] = vin[a, b, c]
    return outs, out_affine


def reach_bounds(
    workspace: Workspace, cone: Cone
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """World box that holds every cone of every workspace pose."""
    apex = workspace.positions_mm
    tip = apex + cone.depth_mm * workspace.normals
    r = cone.radius_mm
    lo = np.minimum(apex.min(axis=0), tip.min(axis=0) - r)
    hi = np.maximum(apex.max(axis=0), tip.max(axis=0) + r)
    return lo, hi


def evaluation_region(
    truth: LabelVolume,
    workspace: Workspace,
    cone: Cone,
    *,
    eval_spacing_mm: float = 2.5,
) -> Anatomy:
    """Evaluation lattice (inside the liver, in reach) and the hinge box around it.

    Parameters
    ----------
    truth : LabelVolume — resampled ground truth covering the reach of the workspace.
    workspace : Workspace
    cone : Cone
    eval_spacing_mm : float — lattice spacing.

    Raises
    ------
    ValueError
        When no liver point is within the sensor's reach.
    """
    lo = truth.affine[:3, 3]
    hi = lo + (np.array(truth.labels.shape) - 1) * np.diag(truth.affine)[:3]
    lo = np.floor(lo / eval_spacing_mm) * eval_spacing_mm  # a world-anchored lattice
    lat = lattice_points(lo, hi, eval_spacing_mm)
    lab = truth.lookup(lat)
    lat = lat[lab >= LABEL_ORGAN]
    lat = lat[in_reach(lat, workspace.positions_mm, workspace.normals, cone)]
    if len(lat) == 0:
        raise ValueError("no liver point lies within the sensor's reach of the workspace")
    half = eval_spacing_mm / 2.0
    box_min = np.minimum(lat.min(axis=0) - half, workspace.positions_mm.min(axis=0))
    box_max = np.maximum(lat.max(axis=0) + half, workspace.positions_mm.max(axis=0))
    return Anatomy(box_min, box_max, lat, truth.lookup(lat) == LABEL_TUMOR)


def crop_truth(
    truth: LabelVolume,
    box_min_mm: NDArray[np.floating],
    box_max_mm: NDArray[np.floating],
    *,
    keep: NDArray[np.bool_] | None = None,
    margin_voxels: int = 1,
) -> tuple[LabelVolume, tuple[slice, slice, slice]]:
    """Crop a world-aligned truth to the box, grown to hold every voxel of ``keep``."""
    spacing = np.diag(truth.affine)[:3]
    origin = truth.affine[:3, 3]
    lo = np.floor((np.asarray(box_min_mm) - origin) / spacing).astype(np.int64) - margin_voxels
    hi = np.ceil((np.asarray(box_max_mm) - origin) / spacing).astype(np.int64) + margin_voxels
    if keep is not None and keep.any():
        idx = np.argwhere(keep)
        lo = np.minimum(lo, idx.min(axis=0) - margin_voxels)
        hi = np.maximum(hi, idx.max(axis=0) + margin_voxels)
    shape = np.array(truth.labels.shape)
    lo = np.clip(lo, 0, shape - 1)
    hi = np.clip(hi + 1, lo + 1, shape)
    sl = (
        slice(int(lo[0]), int(hi[0])),
        slice(int(lo[1]), int(hi[1])),
        slice(int(lo[2]), int(hi[2])),
    )
    affine = truth.affine.copy()
    affine[:3, 3] = origin + lo * spacing
    labels = np.ascontiguousarray(truth.labels[sl])
    return LabelVolume(labels, affine), sl
