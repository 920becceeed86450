"""The liver mesh: watertight, outward, enclosed volume within 3% of the mask volume."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from anatomap.pipeline.phantoms import Phantom, phantom_affine
from anatomap.pipeline.surface import export_mesh, liver_mask, liver_surface


def _check(surface, mask_volume_mm3: float) -> None:
    mesh = surface.to_trimesh()
    assert surface.watertight and mesh.is_watertight
    assert mesh.volume > 0, "faces are oriented outward"
    assert abs(mesh.volume - mask_volume_mm3) / mask_volume_mm3 < 0.03
    # Outward: face normals point away from the centroid on the whole.
    away = np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center - mesh.centroid)
    assert (away > 0).mean() > 0.9


@pytest.mark.parametrize("orientation", ["LPS", "RAS", "RAI"])
def test_sphere_volume_matches_analytic(orientation: str) -> None:
    spacing = (0.8, 0.8, 2.5)
    shape = (100, 100, 36)
    affine = phantom_affine(shape, spacing, orientation)
    ijk = np.indices(shape).reshape(3, -1).T
    world = ijk @ affine[:3, :3].T + affine[:3, 3]
    radius = 30.0
    labels = (np.linalg.norm(world, axis=1) <= radius).reshape(shape).astype(np.uint8)
    lm = liver_mask(labels, affine)
    surface = liver_surface(lm, voxel_mm=1.5)
    _check(surface, lm.volume_mm3)
    exact = 4 / 3 * np.pi * radius**3
    assert abs(surface.mesh_volume_mm3 - exact) / exact < 0.03
    centre = surface.vertices_mm.mean(axis=0)
    assert np.linalg.norm(centre) < 1.0, "the mesh is in world coordinates"


def test_phantom_mesh_volume_and_budget(phantom: Phantom) -> None:
    lm = liver_mask(phantom.labels, phantom.affine)
    surface = liver_surface(lm, face_budget=8000)
    assert len(surface.faces) <= 8000
    _check(surface, lm.volume_mm3)
    assert surface.volume_error < 0.03


def test_mask_keeps_largest_component_and_fills_holes(phantom: Phantom) -> None:
    labels = phantom.labels.copy()
    labels[2:4, 2:4, 2:4] = 1  # a stray island
    centre = tuple(int(c) for c in np.argwhere(labels == 1).mean(axis=0))
    hole = labels[centre[0] - 1 : centre[0] + 2, centre[1] - 1 : centre[1] + 2, centre[2]]
    assert np.all(hole >= 1)
    labels[centre] = 0  # a one-voxel hole inside the liver
    lm = liver_mask(labels, phantom.affine)
    assert lm.dropped_voxels == 8
    idx = np.array(centre) - lm.offset
    assert lm.mask[tuple(idx)]


@pytest.mark.parametrize("ext", ["stl", "obj", "ply"])
def test_export_opens_again(phantom: Phantom, tmp_path: Path, ext: str) -> None:
    lm = liver_mask(phantom.labels, phantom.affine)
    surface = liver_surface(lm, face_budget=6000)
    path = tmp_path / f"liver.{ext}"
    export_mesh(surface, str(path))
    mesh = trimesh.load(path, force="mesh")
    assert len(mesh.faces) == len(surface.faces)
    assert abs(mesh.volume - surface.mesh_volume_mm3) / surface.mesh_volume_mm3 < 1e-3
