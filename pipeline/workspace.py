"""The sensor workspace: the anterior liver surface a laparoscopic probe can reach.

The probe comes from the anterior (+A, world +y) side. The surface mesh is ray-cast
along −y on a regular grid over the coronal (x, z) plane: each grid cell takes the most
anterior surface point above it. Cells whose hit faces point away from the anterior
(steep flanks, overhangs) or miss the liver are dropped, the grid spacing is chosen so
about ``n_vertices`` cells remain, neighbours are 8-connected, edges across cliffs
(longer than ``cliff_factor`` grid spacings) are dropped and the largest connected piece
is kept. Normals come from a plane fit to each vertex's 10 nearest neighbours, oriented
into the organ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from anatomap.planner.geometry.points import knn_normals
from anatomap.planner.scenario import Workspace, grid_edges

__all__ = ["WorkspaceParams", "anterior_workspace", "raycast_top"]

_ANTERIOR = np.array([0.0, 1.0, 0.0])


@dataclass(frozen=True)
class WorkspaceParams:
    """Workspace extraction settings.

    Attributes
    ----------
    n_vertices : int
        Target number of grid vertices (paper: 3600).
    min_anterior_cos : float
        A cell is kept when its surface normal's anterior component is at least this
        (0.2: up to ~78° from facing the probe).
    cliff_factor : float
        Edges longer than this many grid spacings are dropped.
    knn : int
        Neighbours in the normal plane fit.
    """

    n_vertices: int = 3600
    min_anterior_cos: float = 0.2
    cliff_factor: float = 2.5
    knn: int = 10


def raycast_top(
    vertices_mm: NDArray[np.floating],
    faces: NDArray[np.integer],
    origin_xz_mm: tuple[float, float],
    spacing_mm: float,
    shape: tuple[int, int],
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """Most anterior mesh intersection of each grid ray cast along −y.

    Parameters
    ----------
    vertices_mm : (V, 3) float — world RAS+ mm.
    faces : (F, 3) int
    origin_xz_mm : (x0, z0) — world (x, z) of grid cell (0, 0).
    spacing_mm : float — grid step along x and z.
    shape : (nx, nz)

    Returns
    -------
    y_mm : (nx, nz) float64 — y of the hit, NaN where the ray misses.
    face : (nx, nz) int64 — index of the hit face, −1 where the ray misses.
    bary : (nx, nz, 2) float64 — barycentric (u, v) of the hit in its face (weights of
        the face's second and third vertex).
    """
    tri = np.asarray(vertices_mm, dtype=np.float64)[np.asarray(faces)]  # (F, 3, 3)
    x0, z0 = origin_xz_mm
    nx, nz = shape
    tx, tz = tri[:, :, 0], tri[:, :, 2]
    i0 = np.clip(np.ceil((tx.min(1) - x0) / spacing_mm), 0, nx).astype(np.int64)
    i1 = np.clip(np.floor((tx.max(1) - x0) / spacing_mm), -1, nx - 1).astype(np.int64)
    j0 = np.clip(np.ceil((tz.min(1) - z0) / spacing_mm), 0, nz).astype(np.int64)
    j1 = np.clip(np.floor((tz.max(1) - z0) / spacing_mm), -1, nz - 1).astype(np.int64)
    ni, nj = np.maximum(i1 - i0 + 1, 0), np.maximum(j1 - j0 + 1, 0)
    count = ni * nj
    y_out = np.full(shape, np.nan)
    f_out = np.full(shape, -1, dtype=np.int64)
    uv_out = np.zeros((*shape, 2))
    if count.sum() == 0:
        return y_out, f_out, uv_out
    f = np.repeat(np.arange(len(tri)), count)
    start = np.repeat(np.cumsum(count) - count, count)
    local = np.arange(len(f)) - start
    ii = i0[f] + local // nj[f]
    jj = j0[f] + local % nj[f]
    px, pz = x0 + ii * spacing_mm, z0 + jj * spacing_mm
    a, b, c = tri[f, 0], tri[f, 1], tri[f, 2]
    # Barycentric coordinates in the (x, z) plane.
    d = (b[:, 0] - a[:, 0]) * (c[:, 2] - a[:, 2]) - (c[:, 0] - a[:, 0]) * (b[:, 2] - a[:, 2])
    ok = np.abs(d) > 1e-12
    d = np.where(ok, d, 1.0)
    u = ((px - a[:, 0]) * (c[:, 2] - a[:, 2]) - (c[:, 0] - a[:, 0]) * (pz - a[:, 2])) / d
    v = ((b[:, 0] - a[:, 0]) * (pz - a[:, 2]) - (px - a[:, 0]) * (b[:, 2] - a[:, 2])) / d
    eps = 1e-9
    hit = ok & (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps)
    y = a[:, 1] + u * (b[:, 1] - a[:, 1]) + v * (c[:, 1] - a[:, 1])
    cell = (ii * nz + jj)[hit]
    y, fh, uv = y[hit], f[hit], np.stack([u[hit], v[hit]], axis=1)
    order = np.lexsort((y, cell))
    cell, y, fh, uv = cell[order], y[order], fh[order], uv[order]
    last = np.r_[cell[1:] != cell[:-1], True]
    y_out.ravel()[cell[last]] = y[last]
    f_out.ravel()[cell[last]] = fh[last]
    uv_out.reshape(-1, 2)[cell[last]] = uv[last]
    return y_out, f_out, uv_out


def _grid(
    vertices: NDArray[np.float64],
    faces: NDArray[np.int64],
    vertex_normals: NDArray[np.float64],
    spacing: float,
    min_cos: float,
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    nx = math.floor((hi[0] - lo[0]) / spacing) + 1
    nz = math.floor((hi[2] - lo[2]) / spacing) + 1
    x0 = lo[0] + (hi[0] - lo[0] - (nx - 1) * spacing) / 2.0
    z0 = lo[2] + (hi[2] - lo[2] - (nz - 1) * spacing) / 2.0
    y, face, uv = raycast_top(vertices, faces, (x0, z0), spacing, (nx, nz))
    ii, jj = np.nonzero(face >= 0)
    tri = faces[face[ii, jj]]
    u, v = uv[ii, jj, 0:1], uv[ii, jj, 1:2]
    # Smooth surface normal at the hit: vertex normals interpolated over the face.
    n = (1 - u - v) * vertex_normals[tri[:, 0]] + u * vertex_normals[tri[:, 1]]
    n = n + v * vertex_normals[tri[:, 2]]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    keep = n @ _ANTERIOR >= min_cos
    ii, jj, n = ii[keep], jj[keep], n[keep]
    pos = np.stack([x0 + ii * spacing, y[ii, jj], z0 + jj * spacing], axis=1)
    return np.stack([ii, jj], axis=1).astype(np.int64), pos, n


def anterior_workspace(
    vertices_mm: NDArray[np.floating],
    faces: NDArray[np.integer],
    *,
    params: WorkspaceParams | None = None,
) -> tuple[Workspace, float]:
    """Resample the anterior surface of an outward mesh to a grid workspace.

    Parameters
    ----------
    vertices_mm : (V, 3) float — world RAS+ mm.
    faces : (F, 3) int — outward-oriented.
    params : WorkspaceParams

    Returns
    -------
    workspace : Workspace
        Positions on the surface, inward normals, 8-connected cliff-free edges.
    spacing_mm : float
        The grid spacing used.
    """
    p = params or WorkspaceParams()
    v = np.asarray(vertices_mm, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # area-weighted
    vn = np.zeros_like(v)
    for corner in range(3):
        np.add.at(vn, f[:, corner], fn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
    lo, hi = v.min(axis=0), v.max(axis=0)
    spacing = math.sqrt((hi[0] - lo[0]) * (hi[2] - lo[2]) / p.n_vertices)
    for _ in range(4):  # the footprint is not a rectangle: refine the spacing
        grid_ij, pos, normals = _grid(v, f, vn, spacing, p.min_anterior_cos)
        if len(pos) == 0:
            raise ValueError("no anterior-facing surface found")
        ratio = len(pos) / p.n_vertices
        if abs(ratio - 1.0) < 0.02:
            break
        spacing *= math.sqrt(ratio)
    edges, lengths = grid_edges(grid_ij, pos)
    ok = lengths <= p.cliff_factor * spacing
    edges = edges[ok]
    # Keep the largest connected piece.
    n = len(pos)
    adj = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, comp = connected_components(adj, directed=False)
    keep = comp == np.argmax(np.bincount(comp))
    grid_ij, pos, normals = grid_ij[keep], pos[keep], normals[keep]
    edges, lengths = grid_edges(grid_ij, pos)
    ok = lengths <= p.cliff_factor * spacing
    edges, lengths = edges[ok], lengths[ok]
    inward = knn_normals(pos, -normals, k=p.knn)
    return Workspace(pos, inward, edges, lengths, grid_ij), float(spacing)
