"""The scenario store: idempotent re-ingestion, parameter-dependent ids, atomic writes."""

from __future__ import annotations

import shutil
from pathlib import Path

from anatomap.pipeline.ingest import IngestParams, ingest_pair
from anatomap.planner.scenario import list_scenarios


def _tree(store: Path) -> dict[str, tuple[int, int]]:
    return {
        str(p.relative_to(store)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in store.rglob("*")
        if p.is_file()
    }


def test_reingest_is_a_noop(ingested: tuple, pair_dir: Path, tmp_path: Path) -> None:
    res, _ = ingested
    store = tmp_path / "store"
    shutil.copytree(res.path, store / res.scenario_id)
    before = _tree(store)
    again = ingest_pair(pair_dir / "volume-5.nii", pair_dir / "segmentation-5.nii", store)
    assert again.skipped and again.scenario_id == res.scenario_id
    assert again.counts == res.counts
    assert _tree(store) == before
    assert again.seconds < 2.0


def test_new_params_new_id(ingested: tuple, pair_dir: Path, tmp_path: Path) -> None:
    res, _ = ingested
    store = tmp_path / "store"
    shutil.copytree(res.path, store / res.scenario_id)
    other = ingest_pair(
        pair_dir / "volume-5.nii",
        pair_dir / "segmentation-5.nii",
        store,
        params=IngestParams(seed=1, workspace_vertices=900),
    )
    assert not other.skipped and other.scenario_id != res.scenario_id
    assert other.scenario_id.startswith("lits-5-")
    assert 850 <= other.counts["vertices"] <= 950
    ids = [m["id"] for m in list_scenarios(store)]
    assert sorted(ids) == sorted([res.scenario_id, other.scenario_id])


def test_store_holds_only_complete_scenarios(ingested: tuple) -> None:
    res, _ = ingested
    store = res.path.parent
    assert not [p for p in store.iterdir() if p.name.startswith(".")], "no temp dirs left"
    assert {p.name for p in res.path.iterdir()} == {"scenario.json", "arrays.npz", "surface.ply"}


def test_case_id_and_surface_export(ingested: tuple) -> None:
    import trimesh

    res, scn = ingested
    mesh = trimesh.load(res.path / "surface.ply", force="mesh")
    assert mesh.is_watertight and mesh.volume > 0
    assert len(mesh.faces) == len(scn.surface.faces)
