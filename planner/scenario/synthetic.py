"""Synthetic scenarios as in the paper: a curved surface with tumors under it.

World frame RAS+ mm. The organ occupies the slab under a smooth curved surface
``y = h(x, z)`` (+y = anterior, towards the probe), 60 mm thick; the probe moves on the
surface and looks along the inward normal (roughly −y). The surface spans
150 mm × 150 mm and is resampled to a 60 × 60 grid (3600 vertices, 2.5 mm apart).

Layout ``k`` is a pure function of ``(k, seed)``: the same everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from anatomap.planner.geometry.cone import Cone
from anatomap.planner.geometry.points import in_reach, knn_normals, lattice_points
from anatomap.planner.scenario import (
    LABEL_ORGAN,
    LABEL_TUMOR,
    Anatomy,
    LabelVolume,
    Scenario,
    SurfaceMesh,
    Tumor,
    Workspace,
    grid_edges,
)

__all__ = ["SyntheticSpec", "make_synthetic", "surface_height_mm"]


@dataclass(frozen=True)
class SyntheticSpec:
    """Parameters of the synthetic generator (defaults follow the paper)."""

    size_mm: float = 150.0
    grid: int = 60
    thickness_mm: float = 60.0
    n_tumors: tuple[int, int] = (2, 5)
    radius_mm: tuple[float, float] = (5.0, 15.0)
    aspect: tuple[float, float] = (0.75, 1.33)
    points_per_tumor: int = 500
    voxel_mm: float = 1.0
    eval_spacing_mm: float = 2.5
    margin_mm: float = 3.0


def surface_height_mm(x: NDArray[np.float64], z: NDArray[np.float64], size: float) -> NDArray:
    """Height of the curved surface: a broad dome with a gentle ripple (mm)."""
    c = size / 2.0
    dome = 25.0 * np.exp(-((x - c) ** 2 + (z - c) ** 2) / (2 * (0.45 * size) ** 2))
    ripple = 4.0 * np.sin(2 * np.pi * x / size) * np.cos(np.pi * z / size)
    return np.asarray(dome + ripple, dtype=np.float64)


def _random_rotation(rng: np.random.Generator) -> NDArray[np.float64]:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def make_synthetic(
    layout: int,
    *,
    seed: int = 0,
    sensor: Cone | None = None,
    spec: SyntheticSpec | None = None,
) -> Scenario:
    """Build synthetic layout ``layout`` (tumor sizes and positions drawn from ``seed``)."""
    spec = spec or SyntheticSpec()
    sensor = sensor or Cone()
    rng = np.random.default_rng([int(seed), int(layout), 0x5EED])
    size, g = spec.size_mm, spec.grid

    # Workspace: a g × g grid over (x, z), lifted onto the surface.
    u = np.linspace(0.0, size, g)
    ii, jj = np.meshgrid(np.arange(g), np.arange(g), indexing="ij")
    x, z = u[ii.ravel()], u[jj.ravel()]
    y = surface_height_mm(x, z, size)
    positions = np.stack([x, y, z], axis=1)
    normals = knn_normals(positions, np.array([0.0, -1.0, 0.0]), k=10)
    grid_ij = np.stack([ii.ravel(), jj.ravel()], axis=1).astype(np.int64)
    edges, lengths = grid_edges(grid_ij, positions)
    workspace = Workspace(positions, normals, edges, lengths, grid_ij)

    # Tumors: ellipsoids fully within sensor depth under the surface, not overlapping.
    n_tumors = int(rng.integers(spec.n_tumors[0], spec.n_tumors[1] + 1))
    reach = sensor.depth_mm - spec.margin_mm
    tumors_geo: list[tuple[NDArray, NDArray, NDArray]] = []  # centre, axes, rotation
    attempts = 0
    while len(tumors_geo) < n_tumors and attempts < 2000:
        attempts += 1
        r = rng.uniform(*spec.radius_mm)
        semi = r * rng.uniform(*spec.aspect, size=3)
        semi = np.clip(semi, 4.0, 20.0)
        rmax = float(semi.max())
        depth = rng.uniform(spec.margin_mm + rmax, max(spec.margin_mm + rmax, reach - rmax))
        cx, cz = rng.uniform(0.15 * size, 0.85 * size, size=2)
        cy = float(surface_height_mm(np.array([cx]), np.array([cz]), size)[0]) - depth
        centre = np.array([cx, cy, cz])
        if any(np.linalg.norm(centre - c) < rmax + float(a.max()) + 4.0 for c, a, _ in tumors_geo):
            continue
        tumors_geo.append((centre, semi, _random_rotation(rng)))

    # Ground truth on a 1 mm grid over the anatomy box.
    h = surface_height_mm(x, z, size)
    box_min = np.array([0.0, float(h.min()) - sensor.depth_mm - 2.0, 0.0])
    box_max = np.array([size, float(h.max()) + 1.0, size])
    vox = spec.voxel_mm
    shape = tuple(
        int(np.ceil((hi - lo) / vox)) + 1 for lo, hi in zip(box_min, box_max, strict=True)
    )
    affine = np.diag([vox, vox, vox, 1.0])
    affine[:3, 3] = box_min
    gi, gj, gk = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij", sparse=True)
    wx, wy, wz = box_min[0] + gi * vox, box_min[1] + gj * vox, box_min[2] + gk * vox
    top = surface_height_mm(
        np.broadcast_to(wx, (shape[0], 1, shape[2])),
        np.broadcast_to(wz, (shape[0], 1, shape[2])),
        size,
    )
    labels = np.zeros(shape, dtype=np.uint8)
    organ = (wy <= top) & (wy >= top - spec.thickness_mm)
    labels[organ] = LABEL_ORGAN
    tumors: list[Tumor] = []
    for k, (centre, semi, rot) in enumerate(tumors_geo):
        local = np.stack(np.broadcast_arrays(wx - centre[0], wy - centre[1], wz - centre[2]), -1)
        q = (local @ rot) / semi
        labels[np.einsum("...i,...i->...", q, q) <= 1.0] = LABEL_TUMOR
        # 500 points uniformly inside the ellipsoid (rejection sampling in the unit ball).
        pts = np.zeros((0, 3))
        while len(pts) < spec.points_per_tumor:
            cand = rng.uniform(-1, 1, size=(2 * spec.points_per_tumor, 3))
            pts = np.concatenate([pts, cand[np.einsum("ij,ij->i", cand, cand) <= 1.0]])
        pts = pts[: spec.points_per_tumor]
        world = (pts * semi) @ rot.T + centre
        volume = 4.0 / 3.0 * np.pi * float(np.prod(semi))
        tumors.append(Tumor(points_mm=world, volume_mm3=volume, label=k + 1))
    truth = LabelVolume(labels=labels, affine=affine)

    # Evaluation points: a regular lattice inside the organ and within sensor reach.
    lat = lattice_points(box_min, box_max, spec.eval_spacing_mm)
    lab = truth.lookup(lat)
    lat = lat[lab >= LABEL_ORGAN]
    lat = lat[in_reach(lat, positions, normals, sensor)]
    eval_labels = truth.lookup(lat) == LABEL_TUMOR
    anatomy = Anatomy(box_min, box_max, lat, eval_labels)

    # Surface mesh: the workspace grid triangulated (the organ's top face).
    faces = []
    for i in range(g - 1):
        for j in range(g - 1):
            a, b, c, d = i * g + j, i * g + j + 1, (i + 1) * g + j, (i + 1) * g + j + 1
            faces += [(a, b, c), (b, d, c)]
    surface = SurfaceMesh(vertices_mm=positions.copy(), faces=np.array(faces, dtype=np.int64))

    meta = {
        "source": "synthetic",
        "layout": int(layout),
        "seed": int(seed),
        "spec": {k: v for k, v in spec.__dict__.items()},
        "sensor": {"depth_mm": sensor.depth_mm, "half_angle_deg": sensor.half_angle_deg},
        "tumor_radii_mm": [semi.tolist() for _, semi, _ in tumors_geo],
    }
    return Scenario(
        id=f"synthetic-{seed}-{layout}",
        workspace=workspace,
        tumors=tuple(tumors),
        truth=truth,
        anatomy=anatomy,
        meta=meta,
        surface=surface,
    )
