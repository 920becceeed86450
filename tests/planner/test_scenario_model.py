import json

import numpy as np
import pytest

from anatomap.planner.errors import ScenarioError, ScenarioNotFound
from anatomap.planner.scenario import (
    content_hash,
    list_scenarios,
    load_scenario,
    read_manifest,
    save_scenario,
    validate_scenario_id,
)
from anatomap.planner.testing import tiny_scenario


@pytest.fixture(scope="module")
def scn():
    return tiny_scenario()


def test_round_trip_is_exact(scn, tmp_path):
    path = save_scenario(scn, tmp_path)
    back = load_scenario(path)
    assert back.id == scn.id
    assert content_hash(back) == content_hash(scn)
    np.testing.assert_array_equal(back.workspace.edges, scn.workspace.edges)
    np.testing.assert_array_equal(back.truth.labels, scn.truth.labels)
    assert [t.volume_mm3 for t in back.tumors] == [t.volume_mm3 for t in scn.tumors]
    assert back.surface is not None and len(back.surface.faces) == len(scn.surface.faces)
    np.testing.assert_allclose(back.surface.vertices_mm, scn.surface.vertices_mm, atol=1e-4)
    assert back.meta == json.loads(json.dumps(scn.meta))


def test_save_is_atomic_and_idempotent(scn, tmp_path):
    p1 = save_scenario(scn, tmp_path)
    mtime = (p1 / "scenario.json").stat().st_mtime_ns
    p2 = save_scenario(scn, tmp_path)
    assert p1 == p2
    assert (p1 / "scenario.json").stat().st_mtime_ns == mtime  # identical: a no-op
    assert [p.name for p in tmp_path.iterdir()] == [scn.id]  # no temp dirs left behind
    assert [m["id"] for m in list_scenarios(tmp_path)] == [scn.id]


def test_failed_save_leaves_store_unchanged(scn, tmp_path, monkeypatch):
    import anatomap.planner.scenario.store as mod

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(mod, "_write_surface", boom)
    with pytest.raises(OSError):
        save_scenario(scn, tmp_path)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("bad", ["", "../x", "a/b", ".hidden", "x" * 129, "sp ace"])
def test_invalid_ids_are_rejected(bad):
    with pytest.raises(ScenarioError, match="invalid scenario id"):
        validate_scenario_id(bad)


def test_corrupt_manifest_names_the_file(scn, tmp_path):
    path = save_scenario(scn, tmp_path)
    (path / "scenario.json").write_text("{not json")
    with pytest.raises(ScenarioError, match=r"scenario\.json"):
        read_manifest(path)
    with pytest.raises(ScenarioNotFound):
        read_manifest(tmp_path / "nope")


def test_missing_arrays_names_the_file(scn, tmp_path):
    path = save_scenario(scn, tmp_path)
    (path / "arrays.npz").unlink()
    with pytest.raises(ScenarioError, match=r"arrays\.npz"):
        load_scenario(path)


def test_tumor_points_lie_in_their_tumors(scn):
    inside = scn.truth.is_tumor(scn.tumor_points_mm)
    # The truth is a 1 mm voxelisation of the ellipsoids: points on the rim may round out.
    assert inside.mean() > 0.9


def test_workspace_is_8_connected_grid(scn):
    ws = scn.workspace
    deg = np.bincount(ws.edges.ravel(), minlength=ws.n_vertices)
    assert deg.max() == 8 and deg.min() == 3
    assert np.all(ws.normals[:, 1] < 0)  # into the organ (−y)
