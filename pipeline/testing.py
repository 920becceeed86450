"""Small, fast phantoms for tests and examples (real NIfTI files, no data needed)."""

from __future__ import annotations

from anatomap.pipeline.phantoms import Phantom, make_phantom

__all__ = ["SMALL_SHAPE", "SMALL_SPACING_MM", "small_phantom"]

#: A small phantom grid: 112 × 112 × 48 voxels of 1.3 × 1.3 × 3 mm.
SMALL_SHAPE = (112, 112, 48)
SMALL_SPACING_MM = (1.3, 1.3, 3.0)


def small_phantom(seed: int = 5, *, orientation: str = "LPS", n_tumors: int = 3) -> Phantom:
    """Phantom ``seed`` on the small grid (about two seconds to ingest)."""
    return make_phantom(
        seed,
        shape=SMALL_SHAPE,
        spacing_mm=SMALL_SPACING_MM,
        orientation=orientation,
        n_tumors=n_tumors,
    )
