"""Ingest one volume/segmentation pair into a scenario store.

:func:`build_scenario` turns a validated pair into a :class:`anatomap.planner.scenario.Scenario`;
:func:`ingest_pair` adds validation, provenance and the store (idempotent: identical
inputs and parameters map to the same scenario id, and an existing id is skipped).
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from anatomap.pipeline.anatomy import crop_truth, evaluation_region, reach_bounds, resample_nearest
from anatomap.pipeline.discovery import explicit_case
from anatomap.pipeline.errors import InputError
from anatomap.pipeline.provenance import PIPELINE_VERSION, file_record, scenario_id_for
from anatomap.pipeline.surface import liver_mask, liver_surface
from anatomap.pipeline.tumors import sample_points, tumor_components
from anatomap.pipeline.validation import (
    MAX_VOXELS,
    LoadedPair,
    Plausibility,
    check_image,
    check_scenario_plausible,
    load_pair,
)
from anatomap.pipeline.workspace import WorkspaceParams, anterior_workspace
from anatomap.planner.errors import ConfigError, ScenarioError, ScenarioNotFound
from anatomap.planner.geometry.cone import Cone
from anatomap.planner.geometry.points import in_reach
from anatomap.planner.scenario import (
    LABEL_TUMOR,
    LabelVolume,
    Scenario,
    SurfaceMesh,
    Tumor,
    read_manifest,
    save_scenario,
    scenario_dir,
)

__all__ = ["IngestParams", "IngestResult", "build_scenario", "ingest_pair"]


@dataclass(frozen=True)
class IngestParams:
    """Pipeline parameters (all lengths in mm). Recorded in every scenario's meta.

    Attributes
    ----------
    spacing_mm : (3,) float or None
        Voxel spacing to use instead of the header's (needed for identity affines).
    mesh_voxel_mm : float
        Marching-cubes voxel size target.
    face_budget : int
        Most faces of the liver mesh.
    taubin_iterations : int
    workspace_vertices : int
        Target workspace size (paper: 3600).
    min_anterior_cos, cliff_factor : float
        See :class:`anatomap.pipeline.workspace.WorkspaceParams`.
    knn : int
        Normal plane-fit neighbourhood (paper: 10).
    points_per_tumor : int
        Paper: 500.
    min_tumor_volume_mm3 : float
        Smaller tumor components are recorded and skipped.
    eval_spacing_mm : float
        Evaluation lattice spacing.
    truth_spacing_mm : float
        Voxel size of the world-aligned ground-truth volume.
    sensor_depth_mm, sensor_half_angle_deg : float
        The cone sensor that defines "within reach".
    seed : int
        Seeds the tumor point sampling.
    max_voxels : int
        Larger images are rejected before their data are read.
    """

    spacing_mm: tuple[float, float, float] | None = None
    mesh_voxel_mm: float = 1.5
    face_budget: int = 40_000
    taubin_iterations: int = 10
    workspace_vertices: int = 3600
    min_anterior_cos: float = 0.2
    cliff_factor: float = 2.5
    knn: int = 10
    points_per_tumor: int = 500
    min_tumor_volume_mm3: float = 20.0
    eval_spacing_mm: float = 2.5
    truth_spacing_mm: float = 1.0
    sensor_depth_mm: float = 50.0
    sensor_half_angle_deg: float = 30.0
    seed: int = 0
    max_voxels: int = MAX_VOXELS

    def __post_init__(self) -> None:
        for name in ("mesh_voxel_mm", "eval_spacing_mm", "truth_spacing_mm", "cliff_factor"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value > 0):
                raise ConfigError(f"ingest.{name} must be a positive number, got {value!r}")
        for name in ("face_budget", "workspace_vertices", "points_per_tumor", "knn"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value > 0):
                raise ConfigError(f"ingest.{name} must be a positive integer, got {value!r}")
        if self.spacing_mm is not None:
            object.__setattr__(self, "spacing_mm", tuple(float(s) for s in self.spacing_mm))
        Cone(self.sensor_depth_mm, self.sensor_half_angle_deg)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["spacing_mm"] = list(self.spacing_mm) if self.spacing_mm is not None else None
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> IngestParams:
        """Build from a JSON mapping; unknown keys raise :class:`ConfigError`."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown ingest parameter(s) {unknown}; known: {sorted(known)}")
        return cls(**data)

    @property
    def cone(self) -> Cone:
        return Cone(self.sensor_depth_mm, self.sensor_half_angle_deg)


@dataclass(frozen=True)
class IngestResult:
    """Outcome of ingesting one case.

    Attributes
    ----------
    scenario_id : str
    path : Path — the scenario directory.
    skipped : bool — True when the store already held this scenario (nothing redone).
    seconds : float — wall time.
    counts : dict — the scenario's counts (vertices, edges, tumors, ...).
    """

    scenario_id: str
    path: Path
    skipped: bool
    seconds: float
    counts: dict[str, int] = field(default_factory=dict)


def build_scenario(
    pair: LoadedPair,
    scenario_id: str,
    *,
    params: IngestParams,
    meta: dict[str, Any],
    plausibility: Plausibility | None = None,
) -> Scenario:
    """Mesh, workspace, tumors and anatomy region of a validated pair.

    Raises
    ------
    InputError
        When the segmentation yields no usable anterior surface or no liver in reach.
    """
    seg = pair.segmentation_path
    labels, affine = pair.labels, pair.affine
    cone = params.cone
    lm = liver_mask(labels, affine)
    surf = liver_surface(
        lm,
        voxel_mm=params.mesh_voxel_mm,
        face_budget=params.face_budget,
        taubin_iterations=params.taubin_iterations,
    )
    try:
        ws, grid_mm = anterior_workspace(
            surf.vertices_mm,
            surf.faces,
            params=WorkspaceParams(
                n_vertices=params.workspace_vertices,
                min_anterior_cos=params.min_anterior_cos,
                cliff_factor=params.cliff_factor,
                knn=params.knn,
            ),
        )
    except ValueError as exc:
        raise InputError(f"{seg}: no sensor workspace on the liver surface ({exc})") from exc
    comps = tumor_components(labels, affine, min_volume_mm3=params.min_tumor_volume_mm3)

    # Region the truth must cover: the sensor's reach (within the liver) and the tumors.
    r_lo, r_hi = reach_bounds(ws, cone)
    liver_box = np.stack(lm.world_bounds_mm())
    box_lo, box_hi = np.maximum(r_lo, liver_box[0]), np.minimum(r_hi, liver_box[1])
    if comps.kept:  # whole tumors, so their points are drawn from all of them
        t_lo = comps.offset - 0.5
        t_hi = comps.offset + np.array(comps.ids.shape) - 0.5
        corners = np.array(
            [
                [a, b, c]
                for a in (t_lo[0], t_hi[0])
                for b in (t_lo[1], t_hi[1])
                for c in (t_lo[2], t_hi[2])
            ]
        )
        world = corners @ affine[:3, :3].T + affine[:3, 3]
        box_lo, box_hi = (
            np.minimum(box_lo, world.min(axis=0)),
            np.maximum(box_hi, world.max(axis=0)),
        )
    s = params.truth_spacing_mm
    (truth_labels,), t_aff = resample_nearest(
        [labels], np.zeros(3, np.int64), affine, box_lo, box_hi, s
    )
    (ids_any,), _ = resample_nearest([comps.ids], comps.offset, affine, box_lo, box_hi, s)
    ids = ids_any.astype(np.int32, copy=False)
    truth0 = LabelVolume(truth_labels.astype(np.uint8, copy=False), t_aff)
    try:
        anatomy = evaluation_region(truth0, ws, cone, eval_spacing_mm=params.eval_spacing_mm)
    except ValueError as exc:
        raise InputError(f"{seg}: {exc}") from exc
    check_scenario_plausible(
        seg, len(anatomy.eval_points_mm), ws.n_vertices, grid_mm, plausibility or Plausibility()
    )

    rng = np.random.default_rng([int(params.seed), 0x7E57])
    tumors: list[Tumor] = []
    tumor_meta: list[dict[str, Any]] = []
    skipped = list(comps.skipped)
    keep_mask = np.zeros(ids.shape, dtype=bool)

    def unreachable(comp: int, centroid: list[float]) -> dict[str, Any]:
        return {
            "component": comp,
            "volume_mm3": comps.volume_mm3[comp],
            "centroid_mm": centroid,
            "reason": "outside the sensor's reach",
        }

    for comp in comps.kept:
        centroid = np.round(comps.centroid_mm(comp, affine), 3).tolist()
        if not (ids == comp).any():
            skipped.append(unreachable(comp, centroid))
            continue

        def accept(p: np.ndarray, comp: int = comp) -> np.ndarray:
            # In the (world-aligned) scenario truth too, and in this component there.
            ijk = np.rint((p - t_aff[:3, 3]) / s).astype(np.int64)
            inside = np.all((ijk >= 0) & (ijk < np.array(ids.shape)), axis=1)
            ok = np.zeros(len(p), dtype=bool)
            ok[inside] = ids[tuple(ijk[inside].T)] == comp
            return ok

        try:
            pts = sample_points(
                comps.voxels(comp), affine, params.points_per_tumor, seed=rng, accept=accept
            )
        except ValueError:  # too thin to hold points on both grids: use the resampled one
            pts = sample_points(np.argwhere(ids == comp), t_aff, params.points_per_tumor, seed=rng)
        reach = float(in_reach(pts, ws.positions_mm, ws.normals, cone).mean())
        if reach == 0.0:
            skipped.append(unreachable(comp, centroid))
            continue
        keep_mask |= ids == comp
        tumors.append(Tumor(pts, comps.volume_mm3[comp], label=len(tumors) + 1))
        tumor_meta.append(
            {
                "component": comp,
                "volume_mm3": comps.volume_mm3[comp],
                "equivalent_diameter_mm": tumors[-1].equivalent_diameter_mm,
                "centroid_mm": centroid,
                "reach_fraction": reach,
            }
        )
    truth, _ = crop_truth(truth0, anatomy.box_min_mm, anatomy.box_max_mm, keep=keep_mask)
    for t in tumors:
        if not np.all(truth.lookup(t.points_mm) == LABEL_TUMOR):
            raise RuntimeError(f"{seg}: internal error: tumor points outside the truth tumor")
    full_meta = dict(meta)
    full_meta.update(
        {
            "surface": {
                "vertices": len(surf.vertices_mm),
                "faces": len(surf.faces),
                "watertight": surf.watertight,
                "mask_volume_mm3": round(surf.mask_volume_mm3, 3),
                "mesh_volume_mm3": round(surf.mesh_volume_mm3, 3),
                "volume_error": round(surf.volume_error, 6),
                "marching_cubes_block": list(surf.block),
                "dropped_liver_voxels": lm.dropped_voxels,
            },
            "workspace": {"grid_spacing_mm": round(grid_mm, 6)},
            "truth": {"spacing_mm": s, "shape": list(truth.labels.shape)},
            "tumors": tumor_meta,
            "tumors_skipped": skipped,
            "warnings": list(pair.warnings),
        }
    )
    surface = SurfaceMesh(vertices_mm=surf.vertices_mm, faces=surf.faces)
    return Scenario(scenario_id, ws, tuple(tumors), truth, anatomy, full_meta, surface)


def _existing(store: Path, scenario_id: str) -> dict[str, Any] | None:
    try:
        return read_manifest(scenario_dir(store, scenario_id))
    except (ScenarioError, ScenarioNotFound):
        return None


def ingest_pair(
    volume_path: str | os.PathLike[str],
    segmentation_path: str | os.PathLike[str],
    store: str | os.PathLike[str],
    *,
    case_id: str | None = None,
    params: IngestParams | None = None,
    plausibility: Plausibility | None = None,
) -> IngestResult:
    """Validate, convert and store one pair; a no-op when the store already has it.

    Parameters
    ----------
    volume_path, segmentation_path : path — the CT volume and its segmentation.
    store : path — the scenario store (``<store>/<id>/``).
    case_id : str, optional — id prefix (default from the file name, e.g. ``lits-3``).
    params : IngestParams, optional
    plausibility : Plausibility, optional — limits on the anatomy (default
        :class:`~anatomap.pipeline.validation.Plausibility`).

    Raises
    ------
    InputError
        When the input fails validation (nothing is written to the store).
    """
    t0 = time.perf_counter()
    params = params or IngestParams()
    case = explicit_case(volume_path, segmentation_path, case_id=case_id)
    store = Path(store)
    # Cheap header checks first, then digests (which decide whether there is work).
    check_image(case.volume_path, max_voxels=params.max_voxels)
    check_image(case.segmentation_path, max_voxels=params.max_voxels)
    inputs = [
        file_record("volume", case.volume_path),
        file_record("segmentation", case.segmentation_path),
    ]
    pdict = params.to_dict()
    scenario_id = scenario_id_for(case.case_id, inputs, pdict)
    old = _existing(store, scenario_id)
    if old is not None:
        return IngestResult(
            scenario_id,
            scenario_dir(store, scenario_id),
            True,
            time.perf_counter() - t0,
            dict(old.get("counts", {})),
        )
    pair = load_pair(
        case.volume_path,
        case.segmentation_path,
        spacing_mm=params.spacing_mm,
        max_voxels=params.max_voxels,
        plausibility=plausibility,
    )
    meta = {
        "source": "ct",
        "case": case.case_id,
        "inputs": inputs,
        "header": pair.header,
        "pipeline": {"version": PIPELINE_VERSION, "params": pdict},
        "sensor": {
            "depth_mm": params.sensor_depth_mm,
            "half_angle_deg": params.sensor_half_angle_deg,
        },
    }
    scn = build_scenario(pair, scenario_id, params=params, meta=meta, plausibility=plausibility)
    path = save_scenario(scn, store)
    return IngestResult(scenario_id, path, False, time.perf_counter() - t0, scn.counts())
