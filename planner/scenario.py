"""The scenario model: everything one sensing episode needs.

A scenario is independent of where it came from (a synthetic generator or a CT
segmentation). All coordinates are in the world frame, RAS+ millimetres.

On disk a scenario is a directory ``<store>/<id>/`` holding

- ``scenario.json`` — the manifest: id, format version, meta (provenance), counts, tumor
  volumes and the anatomy box;
- ``arrays.npz`` — every array (uncompressed ``numpy.savez``, loadable without nibabel);
- ``surface.ply`` — the organ surface mesh (binary little-endian PLY, float32) for
  viewers such as 3D Slicer and MeshLab, when present; the exact float64 mesh is also
  in the npz.

Directories are written atomically: into a hidden temporary sibling, then renamed.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planner import plyio
from planner.errors import ScenarioError, ScenarioNotFound

__all__ = [
    "FORMAT_VERSION",
    "Anatomy",
    "LabelVolume",
    "Scenario",
    "SurfaceMesh",
    "Tumor",
    "Workspace",
    "grid_edges",
    "list_scenarios",
    "load_scenario",
    "save_scenario",
    "scenario_dir",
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


def scenario_dir(store: str | os.PathLike[str], scenario_id: str) -> Path:
    return Path(store) / validate_scenario_id(scenario_id)


# ----------------------------------------------------------------------------- I/O


def _arrays(scn: Scenario) -> dict[str, np.ndarray]:
    ws = scn.workspace
    arrays: dict[str, np.ndarray] = {
        "workspace_positions_mm": ws.positions_mm,
        "workspace_normals": ws.normals,
        "workspace_edges": ws.edges,
        "workspace_edge_lengths_mm": ws.edge_lengths_mm,
        "workspace_grid_ij": ws.grid_ij,
        "truth_labels": scn.truth.labels,
        "truth_affine": scn.truth.affine,
        "anatomy_box_min_mm": scn.anatomy.box_min_mm,
        "anatomy_box_max_mm": scn.anatomy.box_max_mm,
        "eval_points_mm": scn.anatomy.eval_points_mm,
        "eval_labels": scn.anatomy.eval_labels,
    }
    for k, t in enumerate(scn.tumors):
        arrays[f"tumor_{k}_points_mm"] = t.points_mm
    if scn.surface is not None:
        arrays["surface_vertices_mm"] = scn.surface.vertices_mm
        arrays["surface_faces"] = scn.surface.faces
    return arrays


def content_hash(scn: Scenario) -> str:
    """sha256 over the scenario's arrays and meta: equal hash, equal scenario."""
    h = hashlib.sha256()
    for name, arr in sorted(_arrays(scn).items()):
        h.update(name.encode())
        h.update(str(arr.dtype).encode())
        h.update(str(arr.shape).encode())
        h.update(np.ascontiguousarray(arr).tobytes())
    h.update(json.dumps(scn.meta, sort_keys=True, default=str).encode())
    return h.hexdigest()


def save_scenario(scn: Scenario, store: str | os.PathLike[str], *, overwrite: bool = True) -> Path:
    """Write ``scn`` to ``<store>/<id>/`` atomically and return that directory.

    The files are written into a hidden temporary directory beside the target, flushed
    to disk, and renamed into place, so a reader never sees a half-written scenario.
    Saving a scenario whose content hash equals the stored one is a no-op.
    """
    store = Path(store)
    store.mkdir(parents=True, exist_ok=True)
    target = scenario_dir(store, scn.id)
    digest = content_hash(scn)
    if target.exists():
        try:
            old = json.loads((target / MANIFEST).read_text())
            if old.get("content_sha256") == digest:
                return target
        except (OSError, ValueError):
            pass
        if not overwrite:
            raise ScenarioError(f"{target}: a different scenario with this id already exists")
    tmp = store / f".tmp-{scn.id}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        with open(tmp / ARRAYS, "wb") as f:
            np.savez(f, **_arrays(scn))  # type: ignore[arg-type]
            f.flush()
            os.fsync(f.fileno())
        if scn.surface is not None:
            plyio.write_ply(tmp / SURFACE, scn.surface.vertices_mm, scn.surface.faces)
        manifest = {
            "id": scn.id,
            "format_version": FORMAT_VERSION,
            "content_sha256": digest,
            "counts": scn.counts(),
            "tumors": [
                {
                    "label": t.label,
                    "volume_mm3": t.volume_mm3,
                    "equivalent_diameter_mm": t.equivalent_diameter_mm,
                    "n_points": len(t.points_mm),
                }
                for t in scn.tumors
            ],
            "anatomy_box_mm": [scn.anatomy.box_min_mm.tolist(), scn.anatomy.box_max_mm.tolist()],
            "has_surface": scn.surface is not None,
            "meta": scn.meta,
        }
        with open(tmp / MANIFEST, "w") as f:
            json.dump(manifest, f, indent=2, sort_keys=True, default=str)
            f.flush()
            os.fsync(f.fileno())
        if target.exists():
            trash = store / f".trash-{scn.id}-{uuid.uuid4().hex[:8]}"
            os.rename(target, trash)
            os.rename(tmp, target)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.rename(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def read_manifest(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The manifest of the scenario directory ``path`` (cheap: no arrays are read)."""
    path = Path(path)
    try:
        manifest: dict[str, Any] = json.loads((path / MANIFEST).read_text())
    except FileNotFoundError as exc:
        raise ScenarioNotFound(f"{path}: no {MANIFEST}; not a scenario directory") from exc
    except ValueError as exc:
        raise ScenarioError(f"{path / MANIFEST}: not valid JSON ({exc})") from exc
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ScenarioError(
            f"{path / MANIFEST}: format_version {manifest.get('format_version')!r}, "
            f"this anatomap reads {FORMAT_VERSION}"
        )
    return manifest


def load_scenario(path: str | os.PathLike[str]) -> Scenario:
    """Load the scenario stored in directory ``path``."""
    path = Path(path)
    manifest = read_manifest(path)
    try:
        with np.load(path / ARRAYS, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
    except FileNotFoundError as exc:
        raise ScenarioError(f"{path / ARRAYS}: missing") from exc
    except (OSError, ValueError) as exc:
        raise ScenarioError(f"{path / ARRAYS}: unreadable ({exc})") from exc
    try:
        ws = Workspace(
            positions_mm=a["workspace_positions_mm"],
            normals=a["workspace_normals"],
            edges=a["workspace_edges"],
            edge_lengths_mm=a["workspace_edge_lengths_mm"],
            grid_ij=a["workspace_grid_ij"],
        )
        tumors = tuple(
            Tumor(
                points_mm=a[f"tumor_{k}_points_mm"],
                volume_mm3=float(t["volume_mm3"]),
                label=int(t.get("label", k + 1)),
            )
            for k, t in enumerate(manifest["tumors"])
        )
        truth = LabelVolume(labels=a["truth_labels"], affine=a["truth_affine"])
        anatomy = Anatomy(
            box_min_mm=a["anatomy_box_min_mm"],
            box_max_mm=a["anatomy_box_max_mm"],
            eval_points_mm=a["eval_points_mm"],
            eval_labels=a["eval_labels"].astype(bool),
        )
    except KeyError as exc:
        raise ScenarioError(f"{path / ARRAYS}: missing array {exc}") from exc
    surface = None
    if "surface_vertices_mm" in a:
        surface = SurfaceMesh(vertices_mm=a["surface_vertices_mm"], faces=a["surface_faces"])
    elif manifest.get("has_surface"):
        v, f = plyio.read_ply(path / SURFACE)
        surface = SurfaceMesh(vertices_mm=v, faces=f)
    return Scenario(
        id=manifest["id"],
        workspace=ws,
        tumors=tumors,
        truth=truth,
        anatomy=anatomy,
        meta=manifest.get("meta", {}),
        surface=surface,
    )


def list_scenarios(store: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Manifests of every scenario in ``store``, sorted by id (hidden temp dirs skipped)."""
    store = Path(store)
    if not store.is_dir():
        return []
    out = []
    for d in sorted(store.iterdir()):
        if d.name.startswith(".") or not (d / MANIFEST).is_file():
            continue
        try:
            out.append(read_manifest(d))
        except (ScenarioError, ScenarioNotFound):
            continue
    return out
