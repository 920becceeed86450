"""The scenario model: everything one sensing episode needs.

A scenario is independent of where it came from (a synthetic generator or a CT
segmentation). All coordinates are in the world frame, RAS+ millimetres.

Its on-disk form is :mod:`anatomap.planner.scenario.store`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from anatomap.planner.errors import ScenarioError

__all__ = [
    "FORMAT_VERSION",
    "Anatomy",
    "LabelVolume",
    "Scenario",
    "SurfaceMesh",
    "Tumor",
    "Workspace",
    "grid_edges",
    "grid_faces",
    "validate_scenario_id",
]

FORMAT_VERSION = 1
MANIFEST = "scenario.json"
ARRAYS = "arrays.npz"
SURFACE = "surface.ply"

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# Labels of the ground-truth volume, as LiTS ships them.
LABEL_BACKGROUND = 0
LABEL_ORGAN = 1
LABEL_TUMOR = 2


@dataclass(frozen=True, eq=False)
class Workspace:
    """Sensing poses on the organ surface and the graph connecting them.

    Attributes
    ----------
    positions_mm : (N, 3) float64
        Probe positions on the surface, world frame (RAS+ mm).
    normals : (N, 3) float64
        Unit normals pointing *into* the organ (the sensor axis).
    edges : (E, 2) int64
        Undirected edges ``i < j`` (8-connected grid neighbours).
    edge_lengths_mm : (E,) float64
        Euclidean length of each edge.
    grid_ij : (N, 2) int64
        Row and column of each vertex on the resampling grid (for raster scans and
        top-down figures). Grid cells without a vertex are simply absent.
    """

    positions_mm: FloatArray
    normals: FloatArray
    edges: IntArray
    edge_lengths_mm: FloatArray
    grid_ij: IntArray

    def __post_init__(self) -> None:
        n = len(self.positions_mm)
        _check_shape("workspace.positions_mm", self.positions_mm, (n, 3))
        _check_shape("workspace.normals", self.normals, (n, 3))
        _check_shape("workspace.grid_ij", self.grid_ij, (n, 2))
        e = len(self.edges)
        _check_shape("workspace.edges", self.edges, (e, 2))
        _check_shape("workspace.edge_lengths_mm", self.edge_lengths_mm, (e,))
        if n == 0:
            raise ScenarioError("workspace.positions_mm: the workspace has no vertices")
        if e and (self.edges.min() < 0 or self.edges.max() >= n):
            raise ScenarioError("workspace.edges: vertex index out of range")
        norms = np.linalg.norm(self.normals, axis=1)
        if not np.allclose(norms, 1.0, atol=1e-6):
            raise ScenarioError("workspace.normals: normals must be unit vectors")
        if not np.all(np.isfinite(self.positions_mm)):
            raise ScenarioError("workspace.positions_mm: non-finite coordinates")

    @property
    def n_vertices(self) -> int:
        return len(self.positions_mm)


def grid_faces(grid_ij: IntArray) -> IntArray:
    """Two triangles per complete cell of the workspace grid: a surface for drawing the
    workspace when no mesh is stored ((F, 3) int64 vertex ids)."""
    index = {(int(r), int(c)): k for k, (r, c) in enumerate(np.asarray(grid_ij))}
    faces = []
    for (r, c), a in index.items():
        b, d, e = index.get((r, c + 1)), index.get((r + 1, c)), index.get((r + 1, c + 1))
        if b is not None and d is not None and e is not None:
            faces += [(a, b, e), (a, e, d)]
    return np.array(faces, dtype=np.int64).reshape(-1, 3)


def grid_edges(grid_ij: IntArray, positions_mm: FloatArray) -> tuple[IntArray, FloatArray]:
    """8-connected edges between vertices on neighbouring grid cells.

    Parameters
    ----------
    grid_ij : (N, 2) int
        Grid row/column of each vertex; cells must be unique.
    positions_mm : (N, 3) float
        Vertex positions (for the edge lengths).

    Returns
    -------
    edges : (E, 2) int64, ``i < j``
    lengths_mm : (E,) float64
    """
    grid_ij = np.asarray(grid_ij, dtype=np.int64)
    index = {(int(r), int(c)): k for k, (r, c) in enumerate(grid_ij)}
    if len(index) != len(grid_ij):
        raise ScenarioError("workspace.grid_ij: two vertices share a grid cell")
    pairs = []
    for k, (r, c) in enumerate(grid_ij):
        for dr, dc in ((0, 1), (1, -1), (1, 0), (1, 1)):
            j = index.get((int(r) + dr, int(c) + dc))
            if j is not None:
                pairs.append((min(k, j), max(k, j)))
    edges = np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)
    lengths = np.linalg.norm(positions_mm[edges[:, 0]] - positions_mm[edges[:, 1]], axis=1)
    return edges, lengths.astype(np.float64)


@dataclass(frozen=True, eq=False)
class Tumor:
    """One tumor: ``points_mm`` (P, 3) float64 sampled inside it, and its volume (mm³)."""

    points_mm: FloatArray
    volume_mm3: float
    label: int = 1

    def __post_init__(self) -> None:
        _check_shape("tumor.points_mm", self.points_mm, (len(self.points_mm), 3))
        if len(self.points_mm) == 0:
            raise ScenarioError("tumor.points_mm: a tumor needs at least one point")

    @property
    def equivalent_diameter_mm(self) -> float:
        return float((6.0 * self.volume_mm3 / np.pi) ** (1.0 / 3.0))


@dataclass(frozen=True, eq=False)
class LabelVolume:
    """Ground-truth label volume (0 background, 1 organ, 2 tumor) and its affine.

    Attributes
    ----------
    labels : (X, Y, Z) uint8
    affine : (4, 4) float64
        Voxel index -> world RAS+ mm (as nibabel reports it).
    """

    labels: NDArray[np.uint8]
    affine: FloatArray

    def __post_init__(self) -> None:
        if self.labels.ndim != 3:
            raise ScenarioError(f"truth.labels: expected a 3-D volume, got {self.labels.ndim}-D")
        _check_shape("truth.affine", self.affine, (4, 4))
        if abs(np.linalg.det(self.affine[:3, :3])) < 1e-12:
            raise ScenarioError("truth.affine: singular affine")

    def lookup(self, points_mm: FloatArray) -> NDArray[np.uint8]:
        """Label of the voxel nearest to each point; 0 (background) outside the volume."""
        inv = np.linalg.inv(self.affine)
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        ijk = np.rint(pts @ inv[:3, :3].T + inv[:3, 3]).astype(np.int64)
        shape = np.array(self.labels.shape)
        inside = np.all((ijk >= 0) & (ijk < shape), axis=1)
        out = np.zeros(len(pts), dtype=np.uint8)
        i = ijk[inside]
        out[inside] = self.labels[i[:, 0], i[:, 1], i[:, 2]]
        return out

    def is_tumor(self, points_mm: FloatArray) -> NDArray[np.bool_]:
        return self.lookup(points_mm) == LABEL_TUMOR


@dataclass(frozen=True, eq=False)
class Anatomy:
    """The region A under the workspace that the occupancy map covers.

    Attributes
    ----------
    box_min_mm, box_max_mm : (3,) float64
        Axis-aligned box (world frame) spanned by the hinge lattice.
    eval_points_mm : (P, 3) float64
        Evaluation points: inside the organ and within sensor reach of the workspace.
    eval_labels : (P,) bool
        True where the evaluation point is tumor.
    """

    box_min_mm: FloatArray
    box_max_mm: FloatArray
    eval_points_mm: FloatArray
    eval_labels: NDArray[np.bool_]

    def __post_init__(self) -> None:
        _check_shape("anatomy.box_min_mm", self.box_min_mm, (3,))
        _check_shape("anatomy.box_max_mm", self.box_max_mm, (3,))
        if np.any(self.box_max_mm <= self.box_min_mm):
            raise ScenarioError("anatomy.box_max_mm must exceed box_min_mm on every axis")
        p = len(self.eval_points_mm)
        _check_shape("anatomy.eval_points_mm", self.eval_points_mm, (p, 3))
        _check_shape("anatomy.eval_labels", self.eval_labels, (p,))


@dataclass(frozen=True, eq=False)
class SurfaceMesh:
    """Triangle mesh of the organ surface: vertices (V, 3) mm, faces (F, 3) int, outward."""

    vertices_mm: FloatArray
    faces: IntArray


@dataclass(frozen=True, eq=False)
class Scenario:
    """One sensing scenario. See the module docstring for the on-disk layout."""

    id: str
    workspace: Workspace
    tumors: tuple[Tumor, ...]
    truth: LabelVolume
    anatomy: Anatomy
    meta: dict[str, Any] = field(default_factory=dict)
    surface: SurfaceMesh | None = None

    def __post_init__(self) -> None:
        validate_scenario_id(self.id)

    @property
    def tumor_points_mm(self) -> FloatArray:
        """All tumor points stacked, (sum P_t, 3)."""
        if not self.tumors:
            return np.zeros((0, 3))
        return np.concatenate([t.points_mm for t in self.tumors])

    def counts(self) -> dict[str, int]:
        return {
            "vertices": self.workspace.n_vertices,
            "edges": len(self.workspace.edges),
            "tumors": len(self.tumors),
            "tumor_points": len(self.tumor_points_mm),
            "eval_points": len(self.anatomy.eval_points_mm),
            "eval_positives": int(self.anatomy.eval_labels.sum()),
        }


def _check_shape(name: str, arr: np.ndarray, shape: tuple[int, ...]) -> None:
    if not isinstance(arr, np.ndarray):
        raise ScenarioError(f"{name}: expected a numpy array, got {type(arr).__name__}")
    if arr.shape != shape:
        raise ScenarioError(f"{name}: expected shape {shape}, got {arr.shape}")


_ID_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_.")


def validate_scenario_id(scenario_id: str) -> str:
    """Return the id if it is a safe directory name, else raise :class:`ScenarioError`.

    Ids are 1-128 characters from ``[A-Za-z0-9._-]``, not starting with a dot: this
    rules out path traversal (``..``, ``/``) wherever an id becomes a path.
    """
    if (
        not isinstance(scenario_id, str)
        or not 1 <= len(scenario_id) <= 128
        or scenario_id.startswith(".")
        or not set(scenario_id) <= _ID_CHARS
    ):
        raise ScenarioError(
            f"invalid scenario id {scenario_id!r}: use 1-128 characters from "
            "[A-Za-z0-9._-], not starting with '.'"
        )
    return scenario_id
