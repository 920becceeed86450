"""Discovery of LiTS (one folder or two), MSD Task03 (``._*`` skipped) and explicit pairs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from anatomap.pipeline.discovery import discover, discover_lits, discover_msd
from anatomap.pipeline.errors import InputError


def _touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"")
    return path


def test_lits_one_folder(tmp_path: Path) -> None:
    for n in (10, 2, 0):
        _touch(tmp_path / f"volume-{n}.nii")
        _touch(tmp_path / f"segmentation-{n}.nii.gz")
    _touch(tmp_path / "._volume-3.nii")
    _touch(tmp_path / "notes.txt")
    cases = discover_lits(tmp_path)
    assert [c.case_id for c in cases] == ["lits-0", "lits-2", "lits-10"]
    assert cases[1].segmentation_path.name == "segmentation-2.nii.gz"


def test_lits_two_folders(tmp_path: Path) -> None:
    for n in (1, 4):
        _touch(tmp_path / "volumes" / f"volume-{n}.nii")
        _touch(tmp_path / "segmentations" / f"segmentation-{n}.nii")
    cases = discover([tmp_path])
    assert [c.case_id for c in cases] == ["lits-1", "lits-4"]
    assert cases[0].volume_path.parent.name == "volumes"
    assert cases[0].segmentation_path.parent.name == "segmentations"


def test_lits_missing_partner_named(tmp_path: Path) -> None:
    _touch(tmp_path / "volume-7.nii")
    with pytest.raises(InputError, match=r"volume-7\.nii.*no segmentation-7"):
        discover([tmp_path])


def test_msd_layout_skips_resource_forks(tmp_path: Path) -> None:
    root = tmp_path / "Task03_Liver"
    for n in (3, 0):
        _touch(root / "imagesTr" / f"liver_{n}.nii.gz")
        _touch(root / "labelsTr" / f"liver_{n}.nii.gz")
        _touch(root / "imagesTr" / f"._liver_{n}.nii.gz")
        _touch(root / "labelsTr" / f"._liver_{n}.nii.gz")
    _touch(root / "imagesTs" / "liver_99.nii.gz")
    training = [
        {"image": f"./imagesTr/{p}liver_{n}.nii.gz", "label": f"./labelsTr/{p}liver_{n}.nii.gz"}
        for n in (0, 3)
        for p in ("", "._")
    ]
    (root / "dataset.json").write_text(json.dumps({"name": "Liver", "training": training}))
    cases = discover([root])
    assert [c.case_id for c in cases] == ["msd-liver_0", "msd-liver_3"]
    assert all(not c.volume_path.name.startswith("._") for c in cases)
    # Without dataset.json the folders are matched by name.
    (root / "dataset.json").unlink()
    assert [c.case_id for c in discover_msd(root)] == ["msd-liver_0", "msd-liver_3"]


def test_explicit_pair(tmp_path: Path) -> None:
    v, s = _touch(tmp_path / "ct.nii.gz"), _touch(tmp_path / "mask.nii.gz")
    (case,) = discover([f"{v}:{s}"])
    assert case.case_id == "ct" and case.segmentation_path == s


def test_missing_path(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file or folder"):
        discover([tmp_path / "nope"])
    with pytest.raises(InputError, match="no LiTS or MSD"):
        discover([tmp_path])
