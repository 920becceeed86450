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
