"""LiTS-format phantoms: headers, dtypes, spacing, orientations, determinism."""

from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np

from anatomap.pipeline.phantoms import ORIENTATIONS, make_phantom, write_phantoms
from anatomap.pipeline.provenance import sha256_file


def test_write_phantoms_lits_format(tmp_path: Path) -> None:
    pairs = write_phantoms(tmp_path, 3, 4, shape=(96, 96, 32))
    assert [p[0].name for p in pairs] == ["volume-0.nii", "volume-1.nii", "volume-2.nii"]
    codes = set()
    for vol, seg in pairs:
        v, s = nib.load(vol), nib.load(seg)
        assert v.get_data_dtype() == np.int16
        assert s.get_data_dtype() == np.uint8
        assert v.shape == s.shape == (96, 96, 32)
        np.testing.assert_allclose(v.affine, s.affine)
        assert int(v.header["qform_code"]) == 1 and int(v.header["sform_code"]) == 1
        zooms = v.header.get_zooms()
        assert 0.6 <= zooms[0] <= 1.3 and zooms[0] == zooms[1] and 0.7 <= zooms[2] <= 5.0
        labels = np.asarray(s.dataobj)
        assert set(np.unique(labels)) <= {0, 1, 2} and (labels == 1).any()
        hu = np.asarray(v.dataobj)
        assert hu.min() >= -1024 and hu.max() < 400
        codes.add("".join(nib.aff2axcodes(v.affine)))
    assert codes == set(ORIENTATIONS)


def test_phantoms_are_deterministic(tmp_path: Path) -> None:
    a = write_phantoms(tmp_path / "a", 1, 7, shape=(64, 64, 24))
    b = write_phantoms(tmp_path / "b", 1, 7, shape=(64, 64, 24))
    assert sha256_file(a[0][0]) == sha256_file(b[0][0])
    assert sha256_file(a[0][1]) == sha256_file(b[0][1])


def test_tumors_mostly_shallow() -> None:
    depths = []
    for seed in range(12):
        p = make_phantom(seed, shape=(96, 96, 40), spacing_mm=(2.0, 2.0, 4.0), orientation="RAS")
        assert 0 <= len(p.meta["tumors"]) <= 5
        labels = p.labels
        for t in p.meta["tumors"]:
            centre = np.asarray(t["centre_mm"])
            ijk = np.rint(np.linalg.solve(p.affine, np.r_[centre, 1.0])[:3]).astype(int)
            column = labels[ijk[0], :, ijk[2]]
            top_j = np.flatnonzero(column >= 1).max()  # RAS: j grows anteriorly
            depths.append((top_j - ijk[1]) * 2.0)
    depths_mm = np.array(depths)
    assert len(depths_mm) >= 10
    assert np.mean(depths_mm <= 45.0) >= 0.7


def _sha(path: Path) -> str:
    return sha256_file(path)


def test_default_phantoms_unchanged_by_the_varied_mode(tmp_path: Path) -> None:
    """The default output for existing arguments is byte-identical to before the varied
    mode existed (hashes recorded from that code, as the CI gate's phantoms are)."""
    pairs = write_phantoms(tmp_path, 2, 5, shape=(64, 64, 24))
    assert [(_sha(v), _sha(s)) for v, s in pairs] == [
        (
            "b7ca6241499e372848d89fc699f5c4d827cf599fb4115edca28ada485d3ba95d",
            "6d869ef18db188a932cb61e7d8806c36b73041205354f086a3bce4cd3fd33396",
        ),
        (
            "43d5ebf92040b4ea32562dfc65138a3a3ae8a18944fce21c5ae9470c5bf68dc2",
            "af8620b49da24f0e580a0efc86cc8dace510a3e162ffec510999ba5b40fa39d0",
        ),
    ]


def test_varied_phantoms_span_shape_size_and_tumors() -> None:
    from anatomap.pipeline.phantoms import VARIED

    counts, diameters, scales, volumes, shapes = [], [], [], [], set()
    for n in range(12):  # the `phantoms` suite's twelve (seed 10), on a coarse grid
        p = make_phantom(
            10 * 1000 + n, orientation="RAS", variation=VARIED, spacing_mm=(2.5, 2.5, 4.0)
        )
        assert p.meta["variation"] is True
        counts.append(len(p.meta["tumors"]))
        for t in p.meta["tumors"]:
            d = 2 * np.asarray(t["semi_axes_mm"])
            assert np.all(d >= 5.0 - 1e-9) and np.all(d <= 40.0 + 1e-9)
            diameters.append(float(d.max()))
        scales.append(p.meta["scale"])
        shapes.add(tuple(p.meta["shape"]))
        labels = p.labels
        # The liver stays inside the grid (the grid is sized to it).
        assert (labels == 1).any()
        for ax in range(3):
            assert not np.take(labels, [0, -1], axis=ax).any()
        volumes.append(float((labels >= 1).sum() * np.prod(p.meta["spacing_mm"])) / 1000)
    assert min(counts) >= 1 and max(counts) <= 6 and len(set(counts)) >= 4
    assert min(diameters) < 10 and max(diameters) > 30
    assert max(scales) - min(scales) > 0.2
    assert max(volumes) > 2 * min(volumes)  # liver volume in cm³
    assert len(shapes) == 12


def test_phantoms_command_varied(tmp_path: Path, capsys) -> None:
    from anatomap.cli.entrypoint import main

    assert main(["phantoms", "--out", str(tmp_path), "--count", "1", "--varied"]) == 0
    img = nib.load(tmp_path / "volume-0.nii")
    assert img.get_data_dtype() == np.int16 and 1.0 <= img.header.get_zooms()[0] <= 1.5
    assert main(["phantoms", "--out", str(tmp_path), "--varied", "--shape", "64,64,24"]) == 2
    assert "--varied and --shape are exclusive" in capsys.readouterr().err
