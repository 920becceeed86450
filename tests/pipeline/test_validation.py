"""Bad inputs: each validation failure raises InputError naming the file, and the store
is left exactly as it was."""

from __future__ import annotations

import gzip
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from anatomap.pipeline.errors import InputError
from anatomap.pipeline.ingest import IngestParams, ingest_pair
from anatomap.pipeline.phantoms import Phantom
from anatomap.pipeline.validation import load_pair


def _save(data: np.ndarray, affine: np.ndarray, path: Path, *, codes: int = 1) -> Path:
    img = nib.Nifti1Image(data, affine)
    img.set_qform(affine, code=codes)
    img.set_sform(affine, code=codes)
    nib.save(img, path)
    return path


def _snapshot(store: Path) -> list[tuple[str, int]]:
    return sorted((str(p.relative_to(store)), p.stat().st_size) for p in store.rglob("*"))


# Each maker gets (phantom, folder) and returns (volume, segmentation, the bad file).
Maker = Callable[[Phantom, Path], tuple[Path, Path, Path]]


def _good(p: Phantom, d: Path) -> tuple[Path, Path]:
    return _save(p.hu, p.affine, d / "volume-1.nii"), _save(
        p.labels, p.affine, d / "segmentation-1.nii"
    )


def not_nifti(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v, s = _good(p, d)
    v.write_bytes(b"this is not a NIfTI file at all" * 20)
    return v, s, v


def missing(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v, s = _good(p, d)
    s.unlink()
    return v, s, s


def truncated(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v, s = _good(p, d)
    data = v.read_bytes()
    v.write_bytes(data[: len(data) // 2])
    return v, s, v


def truncated_gzip(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v, s = _good(p, d)
    gz = d / "volume-1.nii.gz"
    gz.write_bytes(gzip.compress(v.read_bytes())[:-5000])
    return gz, s, gz


def not_3d(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v, _ = _good(p, d)
    s = _save(np.stack([p.labels, p.labels], axis=-1), p.affine, d / "segmentation-1.nii")
    return v, s, s


def shape_mismatch(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v, _ = _good(p, d)
    s = _save(p.labels[:, :, :-2], p.affine, d / "segmentation-1.nii")
    return v, s, s


def affine_mismatch(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v, _ = _good(p, d)
    shifted = p.affine.copy()
    shifted[:3, 3] += 5.0
    s = _save(p.labels, shifted, d / "segmentation-1.nii")
    return v, s, s


def bad_labels(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v, _ = _good(p, d)
    lab = p.labels.copy()
    lab[0, 0, 0] = 3
    s = _save(lab, p.affine, d / "segmentation-1.nii")
    return v, s, s


def fractional_labels(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v, _ = _good(p, d)
    lab = p.labels.astype(np.float32)
    lab[0, 0, 0] = 0.5
    s = _save(lab, p.affine, d / "segmentation-1.nii")
    return v, s, s


def no_liver(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v, _ = _good(p, d)
    s = _save(np.zeros_like(p.labels), p.affine, d / "segmentation-1.nii")
    return v, s, s


def no_orientation(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v = _save(p.hu, p.affine, d / "volume-1.nii", codes=0)
    s = _save(p.labels, p.affine, d / "segmentation-1.nii", codes=0)
    return v, s, v


def zero_spacing(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v, s = _good(p, d)
    img = nib.load(v, mmap=False)
    hdr = img.header.copy()
    hdr["pixdim"][2] = 0.0
    hdr.set_qform(None, code=0)
    hdr.set_sform(np.diag([1.3, 0.0, 3.0, 1.0]), code=1)
    nib.save(nib.Nifti1Image(np.asanyarray(img.dataobj), None, hdr), v)
    return v, s, v


def identity_affine(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v = _save(p.hu, np.eye(4), d / "volume-1.nii")
    s = _save(p.labels, np.eye(4), d / "segmentation-1.nii")
    return v, s, v


def implausible_spacing(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    aff = np.diag([1.3, 1.3, 45.0, 1.0])
    v = _save(p.hu, aff, d / "volume-1.nii")
    s = _save(p.labels, aff, d / "segmentation-1.nii")
    return v, s, v


def _with_shape(v: Path, shape: tuple[int, int, int]) -> bytes:
    raw = bytearray(v.read_bytes())
    with v.open("rb") as f:
        hdr = nib.Nifti1Header.from_fileobj(f)
    hdr.set_data_shape(shape)
    raw[:348] = hdr.binaryblock
    return bytes(raw)


def huge_header(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v, s = _good(p, d)
    v.write_bytes(_with_shape(v, (2000, 2000, 200)))
    return v, s, v


def huge_dims(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v, s = _good(p, d)
    v.write_bytes(_with_shape(v, (30000, 30000, 30000)))
    return v, s, v


def huge_gzip_header(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v, s = _good(p, d)
    gz = d / "volume-1.nii.gz"
    gz.write_bytes(gzip.compress(_with_shape(v, (900, 900, 900))))
    return gz, s, gz


def nan_intensities(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    hu = p.hu.astype(np.float32)
    hu[10, 10, 10] = np.nan
    v = _save(hu, p.affine, d / "volume-1.nii")
    s = _save(p.labels, p.affine, d / "segmentation-1.nii")
    return v, s, v


def too_thin(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    k = p.labels.shape[2] // 2
    v = _save(np.ascontiguousarray(p.hu[:, :, k : k + 3]), p.affine, d / "volume-1.nii")
    s = _save(np.ascontiguousarray(p.labels[:, :, k : k + 3]), p.affine, d / "segmentation-1.nii")
    return v, s, v


def few_voxel_liver(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    labels = np.zeros_like(p.labels)
    c = np.argwhere(p.labels == 1)[0]
    labels[c[0], c[1], c[2]] = labels[c[0] + 1, c[1], c[2]] = 1
    v = _save(p.hu, p.affine, d / "volume-1.nii")
    s = _save(labels, p.affine, d / "segmentation-1.nii")
    return v, s, s


def flat_liver(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    labels = np.zeros_like(p.labels)
    z = p.labels.shape[2] // 2
    labels[:, :, z] = p.labels[:, :, z].clip(0, 1)  # one slice of liver: a sheet
    v = _save(p.hu, p.affine, d / "volume-1.nii")
    s = _save(labels, p.affine, d / "segmentation-1.nii")
    return v, s, s


def complex_intensities(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    v = _save(p.hu.astype(np.complex64), p.affine, d / "volume-1.nii")
    s = _save(p.labels, p.affine, d / "segmentation-1.nii")
    return v, s, v


def rgb_intensities(p: Phantom, d: Path) -> tuple[Path, Path, Path]:
    rgb = np.zeros(p.hu.shape, dtype=[("R", "u1"), ("G", "u1"), ("B", "u1")])
    v = _save(rgb, p.affine, d / "volume-1.nii")
    s = _save(p.labels, p.affine, d / "segmentation-1.nii")
    return v, s, v


BAD_INPUTS: list[tuple[Maker, str]] = [
    (too_thin, "too thin to hold an organ"),
    (few_voxel_liver, "cm³"),
    (flat_liver, "the liver spans|cm³"),
    (complex_intensities, "not a real-valued"),
    (rgb_intensities, "not a real-valued"),
    (not_nifti, "not a readable NIfTI"),
    (missing, "no such file"),
    (truncated, "truncated"),
    (truncated_gzip, "truncated|unreadable"),
    (not_3d, "3-D"),
    (shape_mismatch, "shape"),
    (affine_mismatch, "affine differs"),
    (bad_labels, r"outside \{0, 1, 2\}"),
    (fractional_labels, "integers"),
    (no_liver, "no liver"),
    (no_orientation, "no qform or sform"),
    (zero_spacing, "spacing|singular"),
    (identity_affine, "identity affine"),
    (implausible_spacing, "implausible voxel spacing"),
    (huge_header, "header dimensions"),
    (huge_dims, "exceed the limit"),
    (huge_gzip_header, "header dimensions"),
    (nan_intensities, "non-finite"),
]


@pytest.mark.parametrize(("make", "message"), BAD_INPUTS, ids=[m.__name__ for m, _ in BAD_INPUTS])
def test_bad_input_raises_and_store_unchanged(
    make: Maker, message: str, phantom: Phantom, tmp_path: Path, ingested: tuple
) -> None:
    store = tmp_path / "store"
    shutil.copytree(ingested[0].path, store / ingested[0].scenario_id)
    before = _snapshot(store)
    d = tmp_path / "in"
    d.mkdir()
    vol, seg, bad = make(phantom, d)
    t0 = time.perf_counter()
    with pytest.raises(InputError, match=message) as info:
        ingest_pair(vol, seg, store)
    assert str(bad) in str(info.value), "the error names the offending file"
    assert isinstance(info.value, ValueError)
    assert _snapshot(store) == before
    assert time.perf_counter() - t0 < 10


def test_huge_header_fails_fast_without_allocating(phantom: Phantom, tmp_path: Path) -> None:
    import tracemalloc

    tracemalloc.start()
    for make in (huge_header, huge_dims, huge_gzip_header):
        d = tmp_path / make.__name__
        d.mkdir()
        vol, seg, _ = make(phantom, d)
        tracemalloc.reset_peak()
        with pytest.raises(InputError, match="header dimensions"):
            load_pair(vol, seg)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 50e6


def test_identity_affine_accepted_with_spacing(phantom: Phantom, tmp_path: Path) -> None:
    vol, seg, _ = identity_affine(phantom, tmp_path)
    pair = load_pair(vol, seg, spacing_mm=(1.3, 1.3, 3.0))
    np.testing.assert_allclose(pair.spacing_mm, [1.3, 1.3, 3.0])
    assert pair.warnings and "spacing overridden" in pair.warnings[0]
    assert pair.header["volume"]["orientation"] == "RAS"


def test_gzip_pair_loads(phantom: Phantom, tmp_path: Path) -> None:
    v = _save(phantom.hu, phantom.affine, tmp_path / "volume-1.nii.gz")
    s = _save(phantom.labels, phantom.affine, tmp_path / "segmentation-1.nii.gz")
    pair = load_pair(v, s)
    np.testing.assert_array_equal(pair.labels, phantom.labels)
    assert pair.header["volume"]["orientation"] == "LPS"
    assert pair.header["volume"]["dtype"] == "int16"


def test_params_reject_unknown_keys() -> None:
    from anatomap.planner.errors import ConfigError

    with pytest.raises(ConfigError, match="bogus"):
        IngestParams.from_dict({"bogus": 1})
    with pytest.raises(ConfigError, match="eval_spacing_mm"):
        IngestParams(eval_spacing_mm=0)


def test_plausibility_limits_are_configurable(phantom: Phantom, tmp_path: Path) -> None:
    from anatomap.pipeline.validation import Plausibility

    vol, seg = _good(phantom, tmp_path)
    load_pair(vol, seg)  # the phantom passes the defaults
    with pytest.raises(InputError, match="at least 1e"):
        load_pair(vol, seg, plausibility=Plausibility(min_organ_cm3=1e9))
    with pytest.raises(InputError, match="every axis needs at least 5000 mm"):
        load_pair(vol, seg, plausibility=Plausibility(min_organ_extent_mm=5000))
    with pytest.raises(InputError, match="evaluation points"):
        ingest_pair(vol, seg, tmp_path / "store", plausibility=Plausibility(min_eval_points=10**9))
