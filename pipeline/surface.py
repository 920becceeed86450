"""The liver surface: mask clean-up and a watertight, outward, smoothed triangle mesh.

The mesh is built by marching cubes in voxel-index space (unit spacing) and mapped to
the world through the affine with :func:`nibabel.affines.apply_affine` — never both
spacing and affine, which would scale twice. The face budget is met by choosing the
marching-cubes resolution: the mask is block-averaged to voxels of about
``voxel_mm`` (coarser when the budget demands), so the mesh never needs an edge-collapse
decimation step that could break its watertightness.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh
from nibabel.affines import apply_affine
from numpy.typing import NDArray
from scipy import ndimage
from skimage.measure import marching_cubes

__all__ = ["LiverMask", "LiverSurface", "export_mesh", "liver_mask", "liver_surface"]


@dataclass(frozen=True, eq=False)
class LiverMask:
    """The cleaned liver mask, cropped to its bounding box.

    Attributes
    ----------
    mask : (I, J, K) bool
        Liver (labels ≥ 1), largest face-connected component, holes filled.
    offset : (3,) int64
        Voxel index of ``mask[0, 0, 0]`` in the full image.
    affine : (4, 4) float64
        The full image's voxel → world (RAS+ mm) affine.
    dropped_voxels : int
        Liver voxels outside the largest component.
    """

    mask: NDArray[np.bool_]
    offset: NDArray[np.int64]
    affine: NDArray[np.float64]
    dropped_voxels: int

    @property
    def volume_mm3(self) -> float:
        return float(self.mask.sum()) * float(abs(np.linalg.det(self.affine[:3, :3])))

    def world_bounds_mm(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Axis-aligned world box holding every voxel (corners included)."""
        lo = self.offset - 0.5
        hi = self.offset + np.array(self.mask.shape) - 0.5
        corners = np.array(
            [[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])]
        )
        world = apply_affine(self.affine, corners)
        return world.min(axis=0), world.max(axis=0)


def liver_mask(labels: NDArray[np.integer], affine: NDArray[np.floating]) -> LiverMask:
    """Liver = labels ≥ 1, keep the largest component, fill holes, crop to the bbox.

    Parameters
    ----------
    labels : (X, Y, Z) uint8
    affine : (4, 4) float — voxel → world RAS+ mm.
    """
    liver = labels >= 1
    nz = [np.flatnonzero(liver.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    if any(len(n) == 0 for n in nz):
        raise ValueError("the segmentation has no liver voxels")
    lo = np.array([n[0] for n in nz], dtype=np.int64)
    hi = np.array([n[-1] + 1 for n in nz], dtype=np.int64)
    crop = liver[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    comp, n = ndimage.label(crop)
    total = int(crop.sum())
    if n > 1:
        sizes = np.bincount(comp.ravel())
        sizes[0] = 0
        crop = comp == int(np.argmax(sizes))
    dropped = total - int(crop.sum())
    crop = ndimage.binary_fill_holes(crop)
    # Re-crop to the kept component.
    nz = [np.flatnonzero(crop.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    lo2 = np.array([n[0] for n in nz], dtype=np.int64)
    hi2 = np.array([n[-1] + 1 for n in nz], dtype=np.int64)
    crop = np.ascontiguousarray(crop[lo2[0] : hi2[0], lo2[1] : hi2[1], lo2[2] : hi2[2]])
    return LiverMask(crop, lo + lo2, np.asarray(affine, np.float64), dropped)


@dataclass(frozen=True, eq=False)
class LiverSurface:
    """The liver surface mesh.

    Attributes
    ----------
    vertices_mm : (V, 3) float64 — world RAS+ mm.
    faces : (F, 3) int64 — counter-clockwise seen from outside (normals point out).
    mask_volume_mm3, mesh_volume_mm3 : float
    block : (3,) int — marching-cubes block size (voxels per axis).
    watertight : bool
    """

    vertices_mm: NDArray[np.float64]
    faces: NDArray[np.int64]
    mask_volume_mm3: float
    mesh_volume_mm3: float
    block: tuple[int, int, int]
    watertight: bool

    @property
    def volume_error(self) -> float:
        """Relative difference of the enclosed volume from the mask volume."""
        return abs(self.mesh_volume_mm3 - self.mask_volume_mm3) / self.mask_volume_mm3

    def to_trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices_mm, self.faces, process=False)


def _block_mean(mask: NDArray[np.bool_], block: tuple[int, int, int]) -> NDArray[np.float32]:
    pads = [(0, (-n) % b) for n, b in zip(mask.shape, block, strict=True)]
    m = np.pad(mask, pads).astype(np.float32)
    s = m.shape
    m = m.reshape(
        s[0] // block[0], block[0], s[1] // block[1], block[1], s[2] // block[2], block[2]
    )
    return np.asarray(m.mean(axis=(1, 3, 5), dtype=np.float32))


def _march(lm: LiverMask, block: tuple[int, int, int]) -> trimesh.Trimesh:
    frac = np.pad(_block_mean(lm.mask, block), 1)
    verts, faces, _, _ = marching_cubes(frac, level=0.5, allow_degenerate=False)
    b = np.asarray(block, dtype=np.float64)
    # Downsampled index (minus the 1-voxel pad) → index of the block centre in the image.
    ijk = (verts - 1.0) * b + (b - 1.0) / 2.0 + lm.offset
    world = apply_affine(lm.affine, ijk)
    mesh = trimesh.Trimesh(world, faces, process=True)
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        mesh = max(parts, key=lambda p: len(p.faces))
    if mesh.volume < 0:  # e.g. an affine with negative determinant flips the winding
        mesh.invert()
    return mesh


def liver_surface(
    lm: LiverMask,
    *,
    voxel_mm: float = 1.5,
    face_budget: int = 40_000,
    taubin_iterations: int = 10,
) -> LiverSurface:
    """Watertight outward mesh of the liver mask (world RAS+ mm).

    Parameters
    ----------
    lm : LiverMask
    voxel_mm : float
        Target marching-cubes voxel size; each axis is block-averaged by
        ``max(1, round(voxel_mm / spacing))`` voxels.
    face_budget : int
        Largest number of faces; the resolution is coarsened until the mesh fits.
    taubin_iterations : int
        Taubin smoothing passes (λ = 0.5, μ = −0.53; shrink-free).
    """
    spacing = np.linalg.norm(lm.affine[:3, :3], axis=0)
    target = float(voxel_mm)
    mesh = None
    block = (1, 1, 1)
    for _ in range(6):
        block = tuple(int(max(1, round(target / s))) for s in spacing)  # type: ignore[assignment]
        mesh = _march(lm, block)
        if len(mesh.faces) <= face_budget:
            break
        target *= math.sqrt(len(mesh.faces) / face_budget) * 1.05
    assert mesh is not None
    if taubin_iterations > 0:
        trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=0.53, iterations=taubin_iterations)
    if mesh.volume < 0:
        mesh.invert()
    if not mesh.is_watertight:
        trimesh.repair.fill_holes(mesh)
    return LiverSurface(
        vertices_mm=np.asarray(mesh.vertices, dtype=np.float64),
        faces=np.asarray(mesh.faces, dtype=np.int64),
        mask_volume_mm3=lm.volume_mm3,
        mesh_volume_mm3=float(mesh.volume),
        block=block,
        watertight=bool(mesh.is_watertight),
    )


def export_mesh(surface: LiverSurface, path: str) -> None:
    """Write the mesh as STL, OBJ or PLY (by extension) through trimesh."""
    surface.to_trimesh().export(path)
