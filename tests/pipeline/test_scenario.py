"""The ingested scenario: workspace, tumors, anatomy region and provenance."""

from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from anatomap.pipeline.ingest import IngestParams, ingest_pair
from anatomap.pipeline.phantoms import write_pair
from anatomap.pipeline.testing import small_phantom
from anatomap.planner.geometry.cone import Cone
from anatomap.planner.scenario import LABEL_TUMOR, Scenario, load_scenario


def test_workspace_grid(ingested: tuple) -> None:
    _, scn = ingested
    ws = scn.workspace
    assert 3400 <= ws.n_vertices <= 3800
    spacing = scn.meta["workspace"]["grid_spacing_mm"]
    assert ws.edge_lengths_mm.max() <= 2.5 * spacing + 1e-9
    deg = np.bincount(ws.edges.ravel(), minlength=ws.n_vertices)
    assert deg.max() <= 8 and np.median(deg) == 8
    # Normals point into the organ: roughly posterior (−y), and the point just inside is
    # liver.
    assert np.mean(ws.normals[:, 1] < 0) > 0.95
    inside = scn.truth.lookup(ws.positions_mm + 3.0 * ws.normals)
    assert np.mean(inside >= 1) > 0.9
    # The workspace is the anterior surface: nothing of the liver above it.
    above = scn.truth.lookup(ws.positions_mm + np.array([0.0, 4.0, 0.0]))
    assert np.mean(above == 0) > 0.95


def test_every_tumor_point_inside_its_tumor(ingested: tuple, pair_dir: Path) -> None:
    _, scn = ingested
    assert len(scn.tumors) >= 1
    seg = nib.load(pair_dir / "segmentation-5.nii")
    labels = np.asarray(seg.dataobj)
    inv = np.linalg.inv(seg.affine)
    for t in scn.tumors:
        assert t.points_mm.shape == (500, 3)
        assert np.all(scn.truth.lookup(t.points_mm) == LABEL_TUMOR)
        ijk = np.rint(t.points_mm @ inv[:3, :3].T + inv[:3, 3]).astype(int)
        assert np.all(labels[ijk[:, 0], ijk[:, 1], ijk[:, 2]] == LABEL_TUMOR)


def test_tumor_volumes_match_phantom(ingested: tuple, phantom) -> None:
    _, scn = ingested
    truth = sorted(4 / 3 * np.pi * np.prod(t["semi_axes_mm"]) for t in phantom.meta["tumors"])
    got = sorted(t.volume_mm3 for t in scn.tumors)
    assert len(got) == len(truth)
    for g, e in zip(got, truth, strict=True):
        assert abs(g - e) / e < 0.25  # voxelised at 1.3 × 1.3 × 3 mm


def test_anatomy_region(ingested: tuple) -> None:
    _, scn = ingested
    a = scn.anatomy
    pts = a.eval_points_mm
    assert len(pts) > 1000
    assert np.all(pts >= a.box_min_mm - 1e-9) and np.all(pts <= a.box_max_mm + 1e-9)
    assert np.all(scn.truth.lookup(pts) >= 1), "evaluation points lie in the liver"
    np.testing.assert_array_equal(a.eval_labels, scn.truth.lookup(pts) == LABEL_TUMOR)
    assert a.eval_labels.any()
    # Truth is world-aligned at 1 mm.
    np.testing.assert_allclose(np.diag(scn.truth.affine)[:3], [1.0, 1.0, 1.0])
    # Every evaluation point is in some cone (check a sample exactly).
    cone = Cone()
    ws = scn.workspace
    for p in pts[:: max(1, len(pts) // 40)]:
        v = p - ws.positions_mm
        t = np.einsum("ij,ij->i", v, ws.normals)
        radial = np.sqrt(np.maximum(np.einsum("ij,ij->i", v, v) - t * t, 0.0))
        inside = (t >= 0) & (t <= cone.depth_mm) & (radial <= t * cone.tan_half_angle + 1e-6)
        assert inside.any()


def test_provenance(ingested: tuple, pair_dir: Path) -> None:
    from anatomap.pipeline.provenance import sha256_file

    res, scn = ingested
    meta = scn.meta
    files = {r["role"]: r for r in meta["inputs"]}
    assert files["volume"]["file"] == "volume-5.nii"
    assert files["volume"]["sha256"] == sha256_file(pair_dir / "volume-5.nii")
    assert meta["header"]["volume"]["orientation"] == "LPS"
    np.testing.assert_allclose(meta["header"]["volume"]["spacing_mm"], [1.3, 1.3, 3.0])
    assert meta["pipeline"]["params"] == IngestParams().to_dict()
    assert meta["pipeline"]["version"]
    assert res.scenario_id.startswith("lits-5-") and len(res.scenario_id) == len("lits-5-") + 8
    assert meta["surface"]["volume_error"] < 0.03 and meta["surface"]["watertight"]
    assert res.counts == scn.counts()


def _summary(scn: Scenario) -> dict[str, np.ndarray]:
    ws = scn.workspace.positions_mm
    return {
        "ws_min": ws.min(axis=0),
        "ws_max": ws.max(axis=0),
        "ws_mean": ws.mean(axis=0),
        "tumors": np.array([t.points_mm.mean(axis=0) for t in scn.tumors]),
        "box_min": scn.anatomy.box_min_mm,
        "box_max": scn.anatomy.box_max_mm,
        "eval_mean": scn.anatomy.eval_points_mm.mean(axis=0),
    }


def test_orientation_invariance(tmp_path: Path, ingested: tuple) -> None:
    """One phantom written LPS, RAS and with the slice axis flipped: same world scenario."""
    ref = _summary(ingested[1])
    ref_volumes = sorted(t.volume_mm3 for t in ingested[1].tumors)
    for orientation in ("RAS", "RAI"):
        p = small_phantom(orientation=orientation)
        d = tmp_path / orientation
        v, s = write_pair(p, d / "volume-5.nii", d / "segmentation-5.nii")
        scn = load_scenario(ingest_pair(v, s, tmp_path / "store").path)
        assert scn.meta["header"]["volume"]["orientation"] == orientation
        got = _summary(scn)
        for key, value in ref.items():
            assert value.shape == got[key].shape, key
            assert np.max(np.abs(value - got[key])) < 1.0, (orientation, key)
        assert sorted(t.volume_mm3 for t in scn.tumors) == pytest.approx(ref_volumes)
        n_ref = ingested[1].workspace.n_vertices
        assert abs(scn.workspace.n_vertices - n_ref) < 0.02 * n_ref


def test_no_tumor_liver_is_valid_and_small_tumors_skipped(tmp_path: Path) -> None:
    """A liver whose only "tumor" is one voxel (5 mm³): recorded, skipped, still valid."""
    from anatomap.pipeline.phantoms import Phantom

    p = small_phantom(seed=8, n_tumors=0)
    labels = p.labels.copy()
    liver = np.argwhere(labels == 1)
    labels[tuple(liver[len(liver) // 3])] = 2
    q = Phantom(p.hu, labels, p.affine, p.meta)
    v, s = write_pair(q, tmp_path / "volume-8.nii", tmp_path / "segmentation-8.nii")
    scn = load_scenario(ingest_pair(v, s, tmp_path / "store").path)
    assert scn.tumors == ()
    assert scn.workspace.n_vertices > 3000 and len(scn.anatomy.eval_points_mm) > 1000
    (skipped,) = scn.meta["tumors_skipped"]
    assert "volume under" in skipped["reason"] and skipped["volume_mm3"] < 20
