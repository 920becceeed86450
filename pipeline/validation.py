"""Validate a volume/segmentation pair before any heavy work, then load the labels.

Checks, in order (cheap ones first; nothing is allocated for the voxel data until the
headers of both files have passed):

1. the file exists and nibabel reads it as NIfTI-1/2;
2. the header describes a 3-D image (trailing singleton dimensions are dropped);
3. the file can hold the data the header promises (no huge allocation for a lying
   header: the byte count is compared with the file size, or with the gzip trailer);
4. geometry: a qform or sform is present, the spacing is positive, finite and plausible,
   the affine is invertible; an identity affine (LiTS cases 28–47: spacing reads 1 mm) is
   rejected unless the caller supplies the spacing;
5. volume and segmentation agree in shape and affine;
6. the segmentation holds only the labels {0, 1, 2} and some liver (label ≥ 1);
7. the volume's intensities are finite.

Plausibility (:class:`Plausibility`, configurable limits): the image has enough slices
along every axis to hold an organ, its intensities are of a real (integer or float) data
type, and the liver (labels 1 + 2) has at least a minimum volume and extent along every
axis. :func:`check_scenario_plausible` applies the rest once the scenario is built
(evaluation points, workspace resolution against its vertex count).

Every failure raises :class:`~anatomap.pipeline.errors.InputError` naming the file.
"""

from __future__ import annotations

import gzip
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import nibabel as nib
import numpy as np
from numpy.typing import NDArray

from anatomap.pipeline.errors import InputError

__all__ = [
    "LoadedPair",
    "Plausibility",
    "check_image",
    "check_plausible_header",
    "check_scenario_plausible",
    "load_pair",
]

#: Largest image accepted by default (voxels); LiTS' largest is 512 × 512 × 987.
MAX_VOXELS = 1_000_000_000
#: Plausible voxel spacing range (mm).
SPACING_RANGE_MM = (0.05, 20.0)
_GZIP_MAX_RATIO = 1032  # deflate cannot compress better than ~1032:1
_READ_ERRORS = (OSError, EOFError, zlib.error, ValueError, gzip.BadGzipFile, MemoryError)


@dataclass(frozen=True)
class Plausibility:
    """What an ingested anatomy must have for a probe to map it (documented defaults,
    set for real LiTS/MSD livers, which are 0.9-3 litres and 15-25 cm across, and the
    phantoms: a small phantom liver still holds tens of cm³).

    Attributes
    ----------
    min_slices : int — fewest voxels along every image axis.
    min_organ_cm3 : float — smallest liver volume (labels 1 + 2).
    min_organ_extent_mm : float — smallest liver extent along every world axis.
    min_eval_points : int — fewest evaluation points in the sensor's reach.
    min_workspace_spacing_mm : float — finest workspace grid: a workspace of N vertices
        spaced this finely covers N · spacing² of surface (3600 vertices at 0.25 mm:
        2.25 cm²); finer means the surface is too small for the vertex count.
    """

    min_slices: int = 8
    min_organ_cm3: float = 2.0
    min_organ_extent_mm: float = 10.0
    min_eval_points: int = 200
    min_workspace_spacing_mm: float = 0.25


#: Data types whose values are real numbers (kind: signed, unsigned, float).
_REAL_KINDS = "iuf"


def check_plausible_header(path: Path, img: Any, limits: Plausibility) -> None:
    """Enough slices along every axis, and a real-valued data type (no voxel data read)."""
    shape = tuple(int(n) for n in img.header.get_data_shape()[:3])
    if min(shape) < limits.min_slices:
        raise InputError(
            f"{path}: image shape {list(shape)} is too thin to hold an organ: every axis "
            f"needs at least {limits.min_slices} voxels (slices)"
        )
    dtype = np.dtype(img.header.get_data_dtype())
    if dtype.kind not in _REAL_KINDS or dtype.fields is not None:
        raise InputError(
            f"{path}: data type {dtype} is not a real-valued intensity or label type "
            "(expected integers or floats, not complex, RGB or structured values)"
        )


def _check_plausible_organ(
    path: Path, labels: NDArray[np.uint8], affine: NDArray[np.float64], limits: Plausibility
) -> None:
    organ = labels >= 1
    n = int(np.count_nonzero(organ))
    voxel_mm3 = float(abs(np.linalg.det(affine[:3, :3])))
    cm3 = n * voxel_mm3 / 1000.0
    if cm3 < limits.min_organ_cm3:
        raise InputError(
            f"{path}: the liver (labels 1 and 2) is {n} voxels = {cm3:.3g} cm³; at least "
            f"{limits.min_organ_cm3:g} cm³ is needed for a scenario a probe can map"
        )
    idx = [np.flatnonzero(organ.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    lo = np.array([i[0] for i in idx], dtype=np.float64) - 0.5
    hi = np.array([i[-1] for i in idx], dtype=np.float64) + 0.5
    corners = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    world = corners @ affine[:3, :3].T
    extent = world.max(axis=0) - world.min(axis=0)
    if extent.min() < limits.min_organ_extent_mm:
        raise InputError(
            f"{path}: the liver spans {np.round(extent, 1).tolist()} mm (x, y, z); every "
            f"axis needs at least {limits.min_organ_extent_mm:g} mm"
        )


def check_scenario_plausible(
    path: Path, n_eval_points: int, n_vertices: int, grid_mm: float, limits: Plausibility
) -> None:
    """Checks on a built scenario (raise :class:`InputError` naming ``path``)."""
    if n_eval_points < limits.min_eval_points:
        raise InputError(
            f"{path}: only {n_eval_points} evaluation points lie in the sensor's reach; at "
            f"least {limits.min_eval_points} are needed (the liver is too small or too far "
            "from its anterior surface)"
        )
    if grid_mm < limits.min_workspace_spacing_mm:
        raise InputError(
            f"{path}: the anterior surface is too small for a {n_vertices}-vertex workspace "
            f"(grid spacing {grid_mm:.3g} mm, at least {limits.min_workspace_spacing_mm:g} mm "
            "needed)"
        )


@dataclass(frozen=True, eq=False)
class LoadedPair:
    """A validated pair: the segmentation labels and the world geometry.

    Attributes
    ----------
    labels : (X, Y, Z) uint8
        0 background, 1 liver, 2 tumor, in the files' voxel order.
    affine : (4, 4) float64
        Voxel index → world RAS+ mm (with the supplied spacing, if any).
    header : dict
        Provenance summary: shape, spacing_mm, orientation codes, dtypes, form codes.
    warnings : list of str
    """

    volume_path: Path
    segmentation_path: Path
    labels: NDArray[np.uint8]
    affine: NDArray[np.float64]
    header: dict[str, Any]
    warnings: list[str] = field(default_factory=list)

    @property
    def spacing_mm(self) -> NDArray[np.float64]:
        return np.asarray(np.linalg.norm(self.affine[:3, :3], axis=0))

    @property
    def voxel_volume_mm3(self) -> float:
        return float(abs(np.linalg.det(self.affine[:3, :3])))


def _open(path: Path) -> nib.Nifti1Image:
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        img = nib.load(path, mmap=False)  # never map: the file may change under us
    except (*_READ_ERRORS, nib.filebasedimages.ImageFileError) as exc:
        raise InputError(f"{path}: not a readable NIfTI file ({exc})") from exc
    if not isinstance(img, nib.Nifti1Image | nib.Nifti2Image):
        raise InputError(f"{path}: not a NIfTI image (nibabel reads it as {type(img).__name__})")
    return img


def _gzip_isize(path: Path) -> int | None:
    try:
        with open(path, "rb") as f:
            if f.read(2) != b"\x1f\x8b":
                return None
            f.seek(-4, os.SEEK_END)
            return int(struct.unpack("<I", f.read(4))[0])
    except OSError:
        return None


def check_image(path: str | os.PathLike[str], *, max_voxels: int = MAX_VOXELS) -> Any:
    """Open ``path`` lazily and check its header (steps 1–3); return the image.

    No voxel data is read.
    """
    path = Path(path)
    img = _open(path)
    hdr = img.header
    shape = tuple(int(n) for n in hdr.get_data_shape())
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    if len(shape) != 3:
        raise InputError(f"{path}: expected a 3-D image, the header says shape {shape}")
    if min(shape) <= 0:
        raise InputError(f"{path}: header dimension {shape} has an empty axis")
    n_vox = int(np.prod(shape, dtype=np.int64))
    if n_vox > max_voxels:
        raise InputError(
            f"{path}: header dimensions {shape} ({n_vox} voxels) exceed the limit of "
            f"{max_voxels} voxels"
        )
    itemsize = np.dtype(hdr.get_data_dtype()).itemsize
    need = int(hdr.get_data_offset()) + n_vox * itemsize
    size = path.stat().st_size
    isize = _gzip_isize(path)
    if isize is None:
        if size < need:
            raise InputError(
                f"{path}: header dimensions {shape} need {need} bytes but the file has "
                f"{size}: truncated, or the header is wrong"
            )
    elif need < 2**32:
        if isize < need:
            raise InputError(
                f"{path}: header dimensions {shape} need {need} bytes but the compressed "
                f"file holds {isize}: truncated, or the header is wrong"
            )
    elif size * _GZIP_MAX_RATIO < need:
        raise InputError(
            f"{path}: header dimensions {shape} need {need} bytes, more than a "
            f"{size}-byte gzip file can hold"
        )
    return img


def _geometry(
    path: Path, img: Any, spacing_mm: tuple[float, float, float] | None
) -> tuple[NDArray[np.float64], list[str]]:
    hdr = img.header
    warnings: list[str] = []
    qcode, scode = int(hdr["qform_code"]), int(hdr["sform_code"])
    if qcode == 0 and scode == 0:
        raise InputError(f"{path}: no qform or sform (both codes 0): the orientation is unknown")
    zooms = np.asarray(hdr.get_zooms()[:3], dtype=np.float64)
    if not np.all(np.isfinite(zooms)) or np.any(zooms <= 0):
        raise InputError(f"{path}: voxel spacing (pixdim) {zooms.tolist()} must be positive")
    affine = np.asarray(img.affine, dtype=np.float64)
    if not np.all(np.isfinite(affine)):
        raise InputError(f"{path}: the affine has non-finite entries")
    rot = affine[:3, :3]
    if abs(np.linalg.det(rot)) < 1e-9:
        raise InputError(f"{path}: the affine is singular (zero spacing along an axis)")
    if spacing_mm is not None:
        s = np.asarray(spacing_mm, dtype=np.float64)
        if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise InputError(f"{path}: supplied spacing {spacing_mm!r} must be 3 positive mm")
        affine = affine.copy()
        affine[:3, :3] = rot / np.linalg.norm(rot, axis=0) * s
        warnings.append(f"{path.name}: spacing overridden to {s.tolist()} mm")
    elif np.allclose(rot, np.eye(3)):
        raise InputError(
            f"{path}: identity affine (spacing reads 1 mm, as LiTS cases 28-47 carry): "
            "the real spacing is unknown; supply it (--spacing SX,SY,SZ / "
            "IngestParams.spacing_mm)"
        )
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    lo, hi = SPACING_RANGE_MM
    if np.any(spacing < lo) or np.any(spacing > hi):
        raise InputError(
            f"{path}: implausible voxel spacing {np.round(spacing, 4).tolist()} mm "
            f"(expected {lo}-{hi} mm)"
        )
    return affine, warnings


def _header_summary(path: Path, img: Any, affine: NDArray[np.float64]) -> dict[str, Any]:
    hdr = img.header
    return {
        "file": path.name,
        "shape": [int(n) for n in hdr.get_data_shape()[:3]],
        "dtype": str(hdr.get_data_dtype()),
        "spacing_mm": [round(float(s), 6) for s in np.linalg.norm(affine[:3, :3], axis=0)],
        "orientation": "".join(nib.aff2axcodes(affine)),
        "qform_code": int(hdr["qform_code"]),
        "sform_code": int(hdr["sform_code"]),
        "affine": np.round(affine, 6).tolist(),
    }


def _read(path: Path, img: Any, shape: tuple[int, ...]) -> np.ndarray:
    try:
        data = np.asanyarray(img.dataobj)
    except _READ_ERRORS as exc:
        raise InputError(f"{path}: voxel data unreadable or truncated ({exc})") from exc
    return np.asarray(data).reshape(shape)


def _labels(path: Path, img: Any, shape: tuple[int, ...]) -> NDArray[np.uint8]:
    raw = _read(path, img, shape)
    if raw.dtype.kind == "f":
        if not np.all(np.isfinite(raw)):
            raise InputError(f"{path}: the segmentation has non-finite values")
        if not np.array_equal(raw, np.round(raw)):
            raise InputError(f"{path}: segmentation labels must be integers 0, 1, 2")
    elif raw.dtype.kind not in "iub":
        raise InputError(f"{path}: unsupported segmentation data type {raw.dtype}")
    lo, hi = raw.min(), raw.max()
    if lo < 0 or hi > 2:
        bad = np.unique(raw[(raw < 0) | (raw > 2)])[:8]
        raise InputError(
            f"{path}: labels outside {{0, 1, 2}} (found {bad.tolist()}); expected "
            "0 background, 1 liver, 2 tumor"
        )
    labels = raw.astype(np.uint8, copy=False)
    if hi < 1:
        raise InputError(f"{path}: no liver (no voxel labelled 1 or 2)")
    return labels


def _check_intensities(path: Path, img: Any, shape: tuple[int, ...]) -> None:
    slope, inter = img.dataobj.slope, img.dataobj.inter
    if not (np.isfinite(slope) and np.isfinite(inter)):
        raise InputError(f"{path}: non-finite scl_slope/scl_inter ({slope}, {inter})")
    try:
        raw = img.dataobj.get_unscaled()
    except _READ_ERRORS as exc:
        raise InputError(f"{path}: voxel data unreadable or truncated ({exc})") from exc
    raw = np.asarray(raw).reshape(shape)
    if raw.dtype.kind in "fc":
        for k in range(0, shape[2], 16):
            if not np.all(np.isfinite(raw[:, :, k : k + 16])):
                raise InputError(f"{path}: non-finite intensities (NaN or inf) in the volume")


def load_pair(
    volume_path: str | os.PathLike[str],
    segmentation_path: str | os.PathLike[str],
    *,
    spacing_mm: tuple[float, float, float] | None = None,
    max_voxels: int = MAX_VOXELS,
    atol_mm: float = 1e-3,
    plausibility: Plausibility | None = None,
) -> LoadedPair:
    """Validate the pair (see the module docstring) and load the segmentation.

    Parameters
    ----------
    volume_path, segmentation_path : path
        The CT volume and its label map (NIfTI, optionally gzipped).
    spacing_mm : (3,) float, optional
        Voxel spacing to use instead of the header's (keeps the axis directions);
        required for files with an identity affine.
    max_voxels : int
        Reject images with more voxels than this before reading any data.
    atol_mm : float
        Tolerance when comparing the two affines.
    plausibility : Plausibility, optional
        Limits on slices, data types and the liver's size (default :class:`Plausibility`).

    Raises
    ------
    InputError
        On the first failed check, naming the file.
    """
    vpath, spath = Path(volume_path), Path(segmentation_path)
    vimg = check_image(vpath, max_voxels=max_voxels)
    simg = check_image(spath, max_voxels=max_voxels)
    vshape = tuple(int(n) for n in vimg.header.get_data_shape()[:3])
    sshape = tuple(int(n) for n in simg.header.get_data_shape()[:3])
    limits = plausibility or Plausibility()
    check_plausible_header(vpath, vimg, limits)
    check_plausible_header(spath, simg, limits)
    vaff, warnings = _geometry(vpath, vimg, spacing_mm)
    saff, swarn = _geometry(spath, simg, spacing_mm)
    if vshape != sshape:
        raise InputError(f"{spath}: shape {sshape} differs from the volume's {vshape} ({vpath})")
    if not np.allclose(vaff, saff, atol=atol_mm):
        raise InputError(
            f"{spath}: affine differs from the volume's ({vpath}): they are not on one grid"
        )
    _check_intensities(vpath, vimg, vshape)
    labels = _labels(spath, simg, sshape)
    _check_plausible_organ(spath, labels, saff, limits)
    header = {
        "volume": _header_summary(vpath, vimg, vaff),
        "segmentation": _header_summary(spath, simg, saff),
    }
    del swarn  # the same override, already reported for the volume
    return LoadedPair(vpath, spath, labels, vaff, header, warnings)
