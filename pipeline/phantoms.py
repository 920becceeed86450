"""LiTS-format phantoms: CT volume / segmentation pairs with realistic headers.

Each phantom is an abdomen-like body (an elliptic cylinder along the superior axis)
holding a liver made of three jittered, bumpy ellipsoidal lobes (right, left,
caudate) near the anterior wall, with 0–5 ellipsoidal tumors of varied size, most of
them within ~45 mm of the anterior liver surface (so a 50 mm probe sees them). The
anatomy is defined in the world frame (RAS+ mm) and sampled on the voxel grid, so the
same phantom written with different affines is the same patient.

A *varied* mode (:data:`VARIED`, ``anatomap phantoms --varied``; the ``phantoms``
evaluation suite) widens the draws: liver scale 0.7–1.05, lobe semi-axes jittered by
±30 % (shape), lobe bumps up to 14 %, 1–6 tumors of 5–40 mm diameter, and a grid sized
to the liver at 1.0–1.5 mm in-plane. The default draws are unchanged by it.

Files are written as LiTS ships them: ``volume-N.nii`` (int16 Hounsfield units, qform
and sform set, anisotropic spacing: in-plane 0.6–1.3 mm, slices 0.7–5 mm) and
``segmentation-N.nii`` (uint8: 0 background, 1 liver, 2 tumor).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import nibabel as nib
import numpy as np
from numpy.typing import NDArray

from anatomap.planner.storage import atomic_path

__all__ = [
    "ORIENTATIONS",
    "VARIED",
    "Phantom",
    "PhantomAnatomy",
    "Variation",
    "make_anatomy",
    "make_phantom",
    "phantom_affine",
    "write_pair",
    "write_phantoms",
]

#: Voxel-axis orientations the phantoms use (nibabel axis codes of the affine).
ORIENTATIONS = ("LPS", "RAS", "RAI")
_FOV_XY_MM = 220.0  # field of view the anatomy is designed for (scale 1)
_FOV_Z_MM = 170.0
_VARIED_FOV_XY_MM = 260.0  # the varied lobes' extent at scale 1 (x: -107..127 mm)
_VARIED_FOV_Z_MM = 200.0


@dataclass(frozen=True)
class Variation:
    """Ranges of the varied phantoms (see :data:`VARIED`).

    Attributes
    ----------
    scale : (lo, hi) — linear liver/body size factor (1 = an adult liver ~190 mm wide)
    lobe_jitter : (lo, hi) — factor on each lobe semi-axis (the liver's shape)
    bump_amp : (lo, hi) — relative amplitude of the lobes' surface bumps
    n_tumors : (lo, hi) — inclusive tumor count range (placement may find fewer)
    tumor_diameter_mm : (lo, hi) — tumor diameters (every semi-axis within half of it)
    spacing_xy_mm : (lo, hi) — in-plane voxel spacing
    spacing_z_mm : tuple — slice spacings to choose from
    """

    scale: tuple[float, float] = (0.7, 1.05)
    lobe_jitter: tuple[float, float] = (0.7, 1.3)
    bump_amp: tuple[float, float] = (0.03, 0.14)
    n_tumors: tuple[int, int] = (1, 6)
    tumor_diameter_mm: tuple[float, float] = (5.0, 40.0)
    spacing_xy_mm: tuple[float, float] = (1.0, 1.5)
    spacing_z_mm: tuple[float, ...] = (1.5, 2.0, 2.5, 3.0, 4.0, 5.0)


#: The varied phantoms of the ``phantoms`` evaluation suite.
VARIED = Variation()


@dataclass(frozen=True, eq=False)
class PhantomAnatomy:
    """The patient, in the world frame (RAS+ mm), independent of any voxel grid.

    Attributes
    ----------
    body_semi_mm : (2,) float — semi-axes (x, y) of the body's elliptic cross-section.
    lobes : list of (centre (3,), semi-axes (3,), bump direction (3,), bump phase, bump amp)
    tumors : list of (centre (3,), semi-axes (3,))
    hu : dict of tissue → mean HU
    """

    body_semi_mm: NDArray[np.float64]
    lobes: list[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float, float]]
    tumors: list[tuple[NDArray[np.float64], NDArray[np.float64]]]
    hu: dict[str, float]

    def liver(self, x: NDArray, y: NDArray, z: NDArray) -> NDArray[np.bool_]:
        """True inside the liver (broadcasting world coordinates, mm)."""
        inside: NDArray[np.bool_] | None = None
        for centre, semi, u, phase, amp in self.lobes:
            q = (
                ((x - centre[0]) / semi[0]) ** 2
                + ((y - centre[1]) / semi[1]) ** 2
                + ((z - centre[2]) / semi[2]) ** 2
            )
            bump = 1.0 + amp * np.sin((x * u[0] + y * u[1] + z * u[2]) / 18.0 + phase)
            lobe = q <= bump * bump
            inside = lobe if inside is None else inside | lobe
        assert inside is not None
        return inside

    def tumor(self, x: NDArray, y: NDArray, z: NDArray) -> NDArray[np.bool_]:
        """True inside any tumor."""
        out = np.zeros(np.broadcast_shapes(np.shape(x), np.shape(y), np.shape(z)), dtype=bool)
        for centre, semi in self.tumors:
            q = (
                ((x - centre[0]) / semi[0]) ** 2
                + ((y - centre[1]) / semi[1]) ** 2
                + ((z - centre[2]) / semi[2]) ** 2
            )
            out |= q <= 1.0
        return out

    def body(self, x: NDArray, y: NDArray) -> NDArray[np.bool_]:
        return np.asarray((x / self.body_semi_mm[0]) ** 2 + (y / self.body_semi_mm[1]) ** 2 <= 1.0)


def _anterior_top_mm(anat: PhantomAnatomy, x: float, z: float) -> float | None:
    """The most anterior (largest y) liver point above (x, z), or None."""
    ys = np.arange(150.0, -150.0, -0.5)
    inside = anat.liver(np.full_like(ys, x), ys, np.full_like(ys, z))
    hit = np.flatnonzero(inside)
    return float(ys[hit[0]]) if len(hit) else None


def make_anatomy(
    seed: int,
    *,
    scale: float = 1.0,
    n_tumors: int | tuple[int, int] = (0, 5),
    variation: Variation | None = None,
) -> PhantomAnatomy:
    """Draw a patient from ``seed``.

    Parameters
    ----------
    seed : int
    scale : float
        Linear size factor (1 = an adult liver about 190 mm wide).
    n_tumors : int or (lo, hi)
        Number of tumors, or the inclusive range to draw it from.
    variation : Variation, optional
        Wider ranges for lobe shape, bumps and tumor sizes (tumor diameters in mm, not
        scaled); None draws the default phantoms (same numbers of draws, so the default
        stream is untouched by this option).
    """
    rng = np.random.default_rng([int(seed), 0xA7A])
    s = float(scale)
    j = lambda lo, hi, n=3: rng.uniform(lo, hi, size=n)  # noqa: E731
    jitter = (0.88, 1.12) if variation is None else variation.lobe_jitter
    bumps = (0.03, 0.08) if variation is None else variation.bump_amp
    base = [
        (np.array([30.0, 5.0, 0.0]), np.array([62.0, 45.0, 62.0])),  # right lobe
        (np.array([-35.0, 22.0, 12.0]), np.array([45.0, 24.0, 36.0])),  # left lobe
        (np.array([2.0, -18.0, -5.0]), np.array([22.0, 20.0, 26.0])),  # caudate
    ]
    lobes = []
    for centre, semi in base:
        c = (centre + j(-5.0, 5.0)) * s
        a = semi * j(*jitter) * s
        u = rng.normal(size=3)
        lobes.append(
            (
                c,
                a,
                u / np.linalg.norm(u),
                float(rng.uniform(0, 2 * np.pi)),
                float(rng.uniform(*bumps)),
            )
        )
    body = np.array([100.0, 82.0]) * s * rng.uniform(0.97, 1.05, size=2)
    hu = {
        "air": -1000.0,
        "body": float(rng.uniform(10.0, 40.0)),
        "liver": float(rng.uniform(55.0, 70.0)),
        "tumor": float(rng.uniform(25.0, 45.0)),
    }
    anat = PhantomAnatomy(body, lobes, [], hu)
    if isinstance(n_tumors, int):
        count = n_tumors
    else:
        count = int(rng.integers(n_tumors[0], n_tumors[1] + 1))
    lo = np.min([c - a for c, a, *_ in lobes], axis=0)
    hi = np.max([c + a for c, a, *_ in lobes], axis=0)
    unit = rng.normal(size=(26, 3))
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    tumors: list[tuple[NDArray[np.float64], NDArray[np.float64]]] = []
    for _ in range(400 if variation is None else 3000):
        if len(tumors) >= count:
            break
        if variation is None:
            radius = float(np.exp(rng.uniform(np.log(4.0), np.log(16.0)))) * max(s, 0.6)
            semi = radius * rng.uniform(0.8, 1.25, size=3)
        else:
            r_lo, r_hi = (d / 2.0 for d in variation.tumor_diameter_mm)
            radius = float(np.exp(rng.uniform(np.log(r_lo), np.log(r_hi))))
            semi = np.clip(radius * rng.uniform(0.8, 1.25, size=3), r_lo, r_hi)
        x, z = rng.uniform(lo[0], hi[0]), rng.uniform(lo[2], hi[2])
        top = _anterior_top_mm(anat, x, z)
        if top is None:
            continue
        deep = rng.random() < 0.15
        rmax = float(semi.max())
        d_lo, d_hi = (rmax + 2.0, 45.0 - rmax) if not deep else (45.0, 70.0)
        if d_hi <= d_lo:
            continue
        centre = np.array([x, top - rng.uniform(d_lo, d_hi), z])
        shell = centre + unit * (semi * 1.08)
        if not np.all(anat.liver(shell[:, 0], shell[:, 1], shell[:, 2])):
            continue
        if any(np.linalg.norm(centre - c) < rmax + a.max() + 4.0 for c, a in tumors):
            continue
        tumors.append((centre, semi))
    return PhantomAnatomy(body, lobes, tumors, hu)


def phantom_affine(
    shape: tuple[int, int, int],
    spacing_mm: tuple[float, float, float],
    orientation: str,
    *,
    centre_mm: NDArray[np.floating] | None = None,
) -> NDArray[np.float64]:
    """Axis-aligned affine whose voxel centres are centred on ``centre_mm``.

    ``orientation`` is one of :data:`ORIENTATIONS` (``LPS``: i → left, j → posterior,
    as DICOM-derived LiTS files; ``RAS``; ``RAI``: the slice axis flipped). For one shape
    and spacing all three put voxel centres at the same world points.
    """
    if orientation not in ORIENTATIONS:
        raise ValueError(f"orientation must be one of {ORIENTATIONS}, got {orientation!r}")
    centre = np.zeros(3) if centre_mm is None else np.asarray(centre_mm, dtype=np.float64)
    signs = {"LPS": (-1, -1, 1), "RAS": (1, 1, 1), "RAI": (1, 1, -1)}[orientation]
    affine = np.eye(4)
    for ax in range(3):
        step = signs[ax] * float(spacing_mm[ax])
        affine[ax, ax] = step
        affine[ax, 3] = centre[ax] - step * (shape[ax] - 1) / 2.0
    return affine


@dataclass(frozen=True, eq=False)
class Phantom:
    """One sampled phantom: HU volume (X, Y, Z) int16, labels (X, Y, Z) uint8, affine."""

    hu: NDArray[np.int16]
    labels: NDArray[np.uint8]
    affine: NDArray[np.float64]
    meta: dict[str, Any]


def make_phantom(
    seed: int,
    *,
    shape: tuple[int, int, int] | None = None,
    spacing_mm: tuple[float, float, float] | None = None,
    orientation: str | None = None,
    n_tumors: int | tuple[int, int] = (0, 5),
    variation: Variation | None = None,
) -> Phantom:
    """Sample phantom ``seed`` on a voxel grid (options default to seeded draws).

    The anatomy depends only on ``seed``, the field of view and ``n_tumors``; the
    orientation does not change it. With ``variation`` (:data:`VARIED`) the liver's
    scale, shape and tumors are drawn from its wider ranges, ``n_tumors`` from
    ``variation.n_tumors``, and the spacing and grid (unless given) are sized to the
    liver; the default phantoms are unchanged.
    """
    rng = np.random.default_rng([int(seed), 0x9E0])
    if variation is not None:
        return _make_varied(seed, rng, shape, spacing_mm, orientation, variation)
    if spacing_mm is None:
        sxy = float(rng.uniform(0.6, 1.3))
        spacing_mm = (sxy, sxy, float(rng.choice([0.7, 1.0, 1.5, 2.0, 2.5, 3.0, 5.0])))
    if orientation is None:
        orientation = ORIENTATIONS[int(rng.integers(len(ORIENTATIONS)))]
    if shape is None:
        n = int(np.clip(round(_FOV_XY_MM / spacing_mm[0]), 128, 256))
        nz = int(np.clip(round(_FOV_Z_MM / spacing_mm[2]), 32, 200))
        shape = (n, n, nz)
    fov = np.asarray(shape, dtype=np.float64) * np.asarray(spacing_mm)
    scale = float(min(1.0, min(fov[0], fov[1]) / _FOV_XY_MM, fov[2] / _FOV_Z_MM))
    anat = make_anatomy(seed, scale=scale, n_tumors=n_tumors)
    return _sample(seed, rng, anat, shape, spacing_mm, orientation, scale)


def _make_varied(
    seed: int,
    rng: np.random.Generator,
    shape: tuple[int, int, int] | None,
    spacing_mm: tuple[float, float, float] | None,
    orientation: str | None,
    variation: Variation,
) -> Phantom:
    """A varied phantom: scale, spacing and grid from a stream of their own."""
    vrng = np.random.default_rng([int(seed), 0x5A7])
    scale = float(vrng.uniform(*variation.scale))
    if spacing_mm is None:
        sxy = float(vrng.uniform(*variation.spacing_xy_mm))
        spacing_mm = (sxy, sxy, float(vrng.choice(variation.spacing_z_mm)))
    if orientation is None:
        orientation = ORIENTATIONS[int(vrng.integers(len(ORIENTATIONS)))]
    if shape is None:
        # Room for the largest jittered, bumped lobes at this scale (the anatomy is
        # centred in the grid), plus a margin.
        n = int(np.ceil((_VARIED_FOV_XY_MM * scale + 10.0) / spacing_mm[0]))
        nz = max(32, int(np.ceil((_VARIED_FOV_Z_MM * scale + 10.0) / spacing_mm[2])))
        shape = (n, n, nz)
    anat = make_anatomy(seed, scale=scale, n_tumors=variation.n_tumors, variation=variation)
    phantom = _sample(seed, rng, anat, shape, spacing_mm, orientation, scale)
    phantom.meta["variation"] = True
    return phantom


def _sample(
    seed: int,
    rng: np.random.Generator,
    anat: PhantomAnatomy,
    shape: tuple[int, int, int],
    spacing_mm: tuple[float, float, float],
    orientation: str,
    scale: float,
) -> Phantom:
    """Sample ``anat`` on the voxel grid (the world offset drawn from ``rng``)."""
    centre = np.array([0.0, 0.0, 0.0]) + np.round(rng.uniform(-40, 40, size=3), 1)
    affine = phantom_affine(shape, spacing_mm, orientation, centre_mm=centre)
    # Axis-aligned affines: world x depends on i only, y on j only, z on k only.
    xs = affine[0, 0] * np.arange(shape[0]) + affine[0, 3] - centre[0]
    ys = affine[1, 1] * np.arange(shape[1]) + affine[1, 3] - centre[1]
    zs = affine[2, 2] * np.arange(shape[2]) + affine[2, 3] - centre[2]
    x, y = xs[:, None], ys[None, :]
    hu = np.empty(shape, dtype=np.int16)
    labels = np.zeros(shape, dtype=np.uint8)
    body = anat.body(x, y)
    noise_rng = np.random.default_rng([int(seed), 0x401])
    for k, z in enumerate(zs):
        liver = anat.liver(x, y, z)
        tumor = anat.tumor(x, y, z) & liver
        sl = np.where(body, anat.hu["body"], anat.hu["air"])
        sl = np.where(liver, anat.hu["liver"], sl)
        sl = np.where(tumor, anat.hu["tumor"], sl)
        sl = sl + noise_rng.normal(0.0, 12.0, size=sl.shape) * body
        hu[:, :, k] = np.clip(np.rint(sl), -1024, 3071).astype(np.int16)
        labels[:, :, k] = liver.astype(np.uint8) + tumor.astype(np.uint8)
    meta = {
        "seed": int(seed),
        "shape": list(shape),
        "spacing_mm": [float(s) for s in spacing_mm],
        "orientation": orientation,
        "scale": scale,
        "centre_mm": centre.tolist(),
        "tumors": [
            {"centre_mm": (c + centre).tolist(), "semi_axes_mm": a.tolist()} for c, a in anat.tumors
        ],
    }
    return Phantom(hu, labels, affine, meta)


def _save(img: Any, path: Path) -> None:
    """``nib.save`` through :func:`anatomap.planner.storage.atomic_path` (the temporary
    name keeps the ``.nii`` / ``.nii.gz`` suffix nibabel picks the format by)."""
    with atomic_path(path) as tmp:
        nib.save(img, tmp)


def write_pair(
    phantom: Phantom,
    volume_path: str | os.PathLike[str],
    segmentation_path: str | os.PathLike[str],
) -> tuple[Path, Path]:
    """Write ``phantom`` as a LiTS pair (int16 HU volume, uint8 labels), atomically."""
    out = []
    for data, path in ((phantom.hu, volume_path), (phantom.labels, segmentation_path)):
        img = nib.Nifti1Image(data, phantom.affine)
        img.set_qform(phantom.affine, code=1)
        img.set_sform(phantom.affine, code=1)
        img.header.set_xyzt_units("mm", "sec")
        img.header.set_data_dtype(data.dtype)
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        _save(img, p)
        out.append(p)
    return out[0], out[1]


def write_phantoms(
    out_dir: str | os.PathLike[str],
    count: int,
    seed: int,
    *,
    shape: tuple[int, int, int] | None = None,
    n_tumors: int | tuple[int, int] = (0, 5),
    compress: bool = False,
    variation: Variation | None = None,
) -> list[tuple[Path, Path]]:
    """Write ``count`` phantoms as ``volume-N.nii`` / ``segmentation-N.nii`` in ``out_dir``.

    Phantom ``N`` is drawn from ``(seed, N)``; orientations cycle through
    :data:`ORIENTATIONS` so any three consecutive phantoms use all three. With
    ``variation`` (e.g. :data:`VARIED`) the phantoms are varied (see :func:`make_phantom`;
    ``n_tumors`` is then ``variation.n_tumors``).

    Returns
    -------
    list of (volume_path, segmentation_path)
    """
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    out = Path(out_dir)
    ext = ".nii.gz" if compress else ".nii"
    pairs = []
    for n in range(count):
        phantom = make_phantom(
            int(seed) * 1000 + n,
            shape=shape,
            orientation=ORIENTATIONS[(int(seed) + n) % len(ORIENTATIONS)],
            n_tumors=n_tumors,
            variation=variation,
        )
        pairs.append(write_pair(phantom, out / f"volume-{n}{ext}", out / f"segmentation-{n}{ext}"))
    return pairs
