"""The scenario store: one directory per scenario, written atomically.

On disk a scenario is a directory ``<store>/<id>/`` holding

- ``scenario.json`` — the manifest: id, format version, meta (provenance), counts, tumor
  volumes and the anatomy box;
- ``arrays.npz`` — every array (uncompressed ``numpy.savez``, loadable without nibabel);
- ``surface.ply`` — the organ surface mesh (binary little-endian PLY, float32, written
  and read by trimesh) for viewers such as 3D Slicer and MeshLab, when present; the
  exact float64 mesh is also in the npz, and the PLY is only read for stores that lack
  it there.

Directories are written atomically: every file goes into a hidden temporary sibling
directory (each file through :mod:`anatomap.planner.storage`, so it is fsync'd), which
is renamed into place; the store directory is then fsync'd.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from anatomap.planner.errors import ScenarioError, ScenarioNotFound
from anatomap.planner.scenario.model import (
    ARRAYS,
    FORMAT_VERSION,
    MANIFEST,
    SURFACE,
    Anatomy,
    LabelVolume,
    Scenario,
    SurfaceMesh,
    Tumor,
    Workspace,
    validate_scenario_id,
)
from anatomap.planner.storage import TEMP_PREFIX, atomic_path, atomic_write_json, fsync_dir

__all__ = [
    "content_hash",
    "list_scenarios",
    "load_scenario",
    "read_manifest",
    "save_scenario",
    "scenario_dir",
]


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
    tmp = store / f"{TEMP_PREFIX}{scn.id}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        with atomic_path(tmp / ARRAYS) as p, open(p, "wb") as f:
            np.savez(f, **_arrays(scn))  # type: ignore[arg-type]
        if scn.surface is not None:
            _write_surface(tmp / SURFACE, scn.surface)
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
        atomic_write_json(tmp / MANIFEST, manifest, indent=2, sort_keys=True, default=str)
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
    fsync_dir(store)
    return target


def _write_surface(path: Path, surface: SurfaceMesh) -> None:
    """Write ``surface`` to ``path`` as binary little-endian PLY (float32 xyz, mm)."""
    import trimesh

    mesh = trimesh.Trimesh(surface.vertices_mm, surface.faces, process=False)
    with atomic_path(path) as tmp:
        mesh.export(str(tmp), file_type="ply", encoding="binary")


def _read_surface(path: Path) -> SurfaceMesh:
    """Read the triangle mesh in the PLY file ``path`` (any property layout trimesh reads).

    Raises
    ------
    ScenarioError
        Naming ``path`` when it is missing, unreadable or not a triangle mesh.
    """
    import trimesh

    try:
        mesh = trimesh.load(path, file_type="ply", process=False, force="mesh")
    except FileNotFoundError as exc:
        raise ScenarioError(f"{path}: missing") from exc
    except Exception as exc:  # trimesh raises ValueError, IndexError, KeyError, ... on bad input
        raise ScenarioError(f"{path}: not a readable PLY mesh ({exc!r})") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ScenarioError(f"{path}: no triangle faces")
    vertices = np.array(mesh.vertices, dtype=np.float64)
    faces = np.array(mesh.faces, dtype=np.int64)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ScenarioError(f"{path}: face indices out of range of {len(vertices)} vertices")
    return SurfaceMesh(vertices_mm=vertices, faces=faces)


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
        surface = _read_surface(path / SURFACE)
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
