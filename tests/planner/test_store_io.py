"""The scenario store's surface PLY: written and read through trimesh."""

import json

import numpy as np
import pytest
import trimesh

from anatomap.planner.errors import ScenarioError
from anatomap.planner.scenario import content_hash, load_scenario, save_scenario
from anatomap.planner.testing import tiny_scenario


@pytest.fixture(scope="module")
def scn():
    return tiny_scenario()


def _drop_npz_surface(path):
    """Make ``path`` look like a store without the float64 mesh in the npz (PLY only)."""
    with np.load(path / "arrays.npz") as z:
        arrays = {k: z[k] for k in z.files if not k.startswith("surface_")}
    np.savez(path / "arrays.npz", **arrays)


def test_surface_ply_is_binary_float32_and_opens_in_trimesh(scn, tmp_path):
    path = save_scenario(scn, tmp_path)
    raw = (path / "surface.ply").read_bytes()
    header = raw[: raw.index(b"end_header\n")].decode()
    assert "format binary_little_endian 1.0" in header
    assert "property float x" in header
    mesh = trimesh.load(path / "surface.ply", file_type="ply", process=False, force="mesh")
    np.testing.assert_array_equal(mesh.faces, scn.surface.faces)
    np.testing.assert_array_equal(
        mesh.vertices, scn.surface.vertices_mm.astype(np.float32).astype(np.float64)
    )


def test_load_prefers_exact_npz_mesh(scn, tmp_path):
    path = save_scenario(scn, tmp_path)
    (path / "surface.ply").write_bytes(b"garbage")  # never read: the npz has the mesh
    back = load_scenario(path)
    np.testing.assert_array_equal(back.surface.vertices_mm, scn.surface.vertices_mm)
    assert content_hash(back) == content_hash(scn)


def test_ply_only_store_reads_the_ply(scn, tmp_path):
    path = save_scenario(scn, tmp_path)
    _drop_npz_surface(path)
    back = load_scenario(path)
    assert back.surface.vertices_mm.dtype == np.float64 and back.surface.faces.dtype == np.int64
    np.testing.assert_array_equal(back.surface.faces, scn.surface.faces)
    np.testing.assert_allclose(back.surface.vertices_mm, scn.surface.vertices_mm, atol=1e-4)


def test_ply_with_vertex_colors_is_read_correctly(scn, tmp_path):
    path = save_scenario(scn, tmp_path)
    _drop_npz_surface(path)
    v, f = scn.surface.vertices_mm, scn.surface.faces
    colors = np.tile(np.array([[200, 10, 10, 255]], np.uint8), (len(v), 1))
    mesh = trimesh.Trimesh(v, f, vertex_colors=colors, process=False)
    mesh.export(path / "surface.ply", file_type="ply")
    assert b"property uchar red" in (path / "surface.ply").read_bytes()[:1000]
    back = load_scenario(path)
    np.testing.assert_array_equal(back.surface.faces, f)
    np.testing.assert_allclose(back.surface.vertices_mm, v, atol=1e-4)


def test_ply_with_extra_float_property_is_read_correctly(scn, tmp_path):
    """A hand-written PLY with ``property float quality`` between the coordinates and the
    faces: a reader that assumes 12-byte vertices would misread every face."""
    path = save_scenario(scn, tmp_path)
    _drop_npz_surface(path)
    v = scn.surface.vertices_mm.astype("<f4")
    f = scn.surface.faces.astype("<i4")
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property float quality\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    vrec = np.empty(len(v), dtype=[("xyz", "<f4", (3,)), ("quality", "<f4")])
    vrec["xyz"] = v
    vrec["quality"] = np.linspace(0, 1, len(v))
    frec = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    frec["n"] = 3
    frec["idx"] = f
    (path / "surface.ply").write_bytes(header.encode() + vrec.tobytes() + frec.tobytes())
    back = load_scenario(path)
    np.testing.assert_array_equal(back.surface.faces, scn.surface.faces)
    np.testing.assert_array_equal(back.surface.vertices_mm, v.astype(np.float64))


@pytest.mark.parametrize(
    "mangle",
    [
        lambda raw: b"this is not a mesh at all\n" * 20,
        lambda raw: b"",
        lambda raw: raw[: len(raw) // 2],  # truncated body
        lambda raw: raw[: raw.index(b"end_header")],  # header only, unterminated
    ],
    ids=["garbage", "empty", "truncated", "header-only"],
)
def test_corrupt_ply_raises_scenario_error_naming_the_file(scn, tmp_path, mangle):
    path = save_scenario(scn, tmp_path)
    _drop_npz_surface(path)
    ply = path / "surface.ply"
    ply.write_bytes(mangle(ply.read_bytes()))
    with pytest.raises(ScenarioError, match=r"surface\.ply"):
        load_scenario(path)


def test_missing_ply_raises_scenario_error_naming_the_file(scn, tmp_path):
    path = save_scenario(scn, tmp_path)
    _drop_npz_surface(path)
    (path / "surface.ply").unlink()
    assert json.loads((path / "scenario.json").read_text())["has_surface"]
    with pytest.raises(ScenarioError, match=r"surface\.ply"):
        load_scenario(path)
