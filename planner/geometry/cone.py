"""The cone sensor: an abstraction of a swept laparoscopic ultrasound probe.

The sensor volume at a pose is a solid right circular cone with its apex at the probe
position and its axis along the inward surface normal. The paper gives no dimensions;
the defaults (50 mm deep, 30° half-angle, so a 58 mm wide footprint at full depth)
resemble a laparoscopic ultrasound transducer's field of view.

The sensor is noiseless (as in the paper): a point inside the cone is labelled by the
ground-truth volume.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.spatial import cKDTree

from anatomap.planner.caching import BALL_OFFSETS_CACHE_SIZE, BoundedCache
from anatomap.planner.errors import ConfigError
from anatomap.planner.kernels import cone_lattice_hits

__all__ = ["Cone", "LatticeIndex", "lattice_ball"]


@dataclass(frozen=True)
class Cone:
    """Cone sensor geometry.

    Parameters
    ----------
    depth_mm : float
        Axial reach of the sensor from the apex (mm). Default 50.
    half_angle_deg : float
        Half of the opening angle (degrees), in (0, 90). Default 30.
    """

    depth_mm: float = 50.0
    half_angle_deg: float = 30.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.depth_mm) and self.depth_mm > 0):
            raise ConfigError(f"sensor.depth_mm must be a positive number, got {self.depth_mm!r}")
        if not (0 < self.half_angle_deg < 90):
            raise ConfigError(
                f"sensor.half_angle_deg must be in (0, 90) degrees, got {self.half_angle_deg!r}"
            )

    @property
    def tan_half_angle(self) -> float:
        return math.tan(math.radians(self.half_angle_deg))

    @property
    def radius_mm(self) -> float:
        """Radius of the cone's base (footprint at full depth)."""
        return self.depth_mm * self.tan_half_angle

    @property
    def slant_mm(self) -> float:
        """Largest distance from the apex to any point of the cone."""
        return math.hypot(self.depth_mm, self.radius_mm)

    @property
    def volume_mm3(self) -> float:
        return math.pi * self.radius_mm**2 * self.depth_mm / 3.0

    def enclosing_ball(self) -> tuple[float, float]:
        """Smallest ball holding the cone: (distance of its centre along the axis, radius)."""
        h, r = self.depth_mm, self.radius_mm
        c = min(h, (h * h + r * r) / (2 * h))
        return c, max(c, math.hypot(h - c, r))

    def contains(
        self, apex_mm: NDArray[np.floating], axis: NDArray[np.floating], points_mm: NDArray
    ) -> NDArray[np.bool_]:
        """Exact point-in-cone test for one pose.

        Parameters
        ----------
        apex_mm : (3,) float — the probe position.
        axis : (3,) float — unit sensor axis (inward normal).
        points_mm : (P, 3) float — query points.

        Returns
        -------
        (P,) bool
        """
        v = np.asarray(points_mm, dtype=np.float64) - apex_mm
        t = v @ axis
        radial2 = np.einsum("ij,ij->i", v, v) - t * t
        lim = t * self.tan_half_angle
        return (t >= 0.0) & (t <= self.depth_mm) & (radial2 <= lim * lim + 1e-9)

    def incidence(
        self,
        apexes_mm: NDArray[np.floating],
        axes: NDArray[np.floating],
        points_mm: NDArray[np.floating],
        *,
        tree: cKDTree | None = None,
    ) -> sparse.csr_matrix:
        """Which points lie in which pose's cone, as a sparse (poses × points) bool matrix."""
        points_mm = np.asarray(points_mm, dtype=np.float64)
        if tree is None:
            tree = cKDTree(points_mm)
        # Candidates from the cone's smallest enclosing ball (centre on the axis), then
        # the exact test.
        c, radius = self.enclosing_ball()
        centres = np.asarray(apexes_mm, dtype=np.float64) + c * np.asarray(axes, dtype=np.float64)
        candidates = tree.query_ball_point(centres, r=radius + 1e-9, workers=-1)
        rows: list[NDArray[np.int64]] = []
        cols: list[NDArray[np.int64]] = []
        for k, cand in enumerate(candidates):
            if not cand:
                continue
            idx = np.fromiter(cand, dtype=np.int64, count=len(cand))
            inside = idx[self.contains(apexes_mm[k], axes[k], points_mm[idx])]
            rows.append(np.full(len(inside), k, dtype=np.int64))
            cols.append(inside)
        r = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        cc = np.concatenate(cols) if cols else np.zeros(0, np.int64)
        data = np.ones(len(r), dtype=bool)
        return sparse.csr_matrix((data, (r, cc)), shape=(len(apexes_mm), len(points_mm)))


# (radius rounded to 1e-6 mm, lattice spacing mm) -> integer cell offsets of the ball.
_OFFSETS: BoundedCache[tuple[float, float], NDArray[np.int64]] = BoundedCache(
    BALL_OFFSETS_CACHE_SIZE
)


@dataclass(frozen=True, eq=False)
class LatticeIndex:
    """A regular lattice with a subset of its cells numbered (the query points).

    Attributes
    ----------
    origin_mm : (3,) float — world position of cell (0, 0, 0).
    spacing_mm : float — lattice spacing.
    ids : (X, Y, Z) int64 — id of the point in each cell, -1 where there is none.
    """

    origin_mm: NDArray[np.float64]
    spacing_mm: float
    ids: NDArray[np.int64]
    _offsets: dict[float, NDArray[np.int64]] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    def _ball_offsets(self, radius_mm: float) -> NDArray[np.int64]:
        """Integer cell offsets (S, 3) within ``radius_mm`` + one cell of a centre cell
        (cached per radius and spacing; shared, so treat as read-only)."""
        mine = self._offsets.get(radius_mm)
        if mine is not None:
            return mine
        spacing = self.spacing_mm

        def build() -> NDArray[np.int64]:
            r = int(np.ceil(radius_mm / spacing)) + 1
            g = np.arange(-r, r + 1)
            off = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
            keep = np.linalg.norm(off, axis=1) * spacing <= radius_mm + spacing
            return off[keep]

        out = _OFFSETS.get_or_create((round(radius_mm, 6), spacing), build)
        self._offsets[radius_mm] = out
        return out

    def cell_ids(self, points_mm: NDArray[np.floating]) -> NDArray[np.int64]:
        """Ids of the lattice points whose cells (the cube of side ``spacing_mm`` centred on
        each) hold the given points, one per distinct cell; cells without a point and
        points off the lattice are left out."""
        ijk = np.rint((np.asarray(points_mm, dtype=np.float64) - self.origin_mm) / self.spacing_mm)
        ijk = ijk.astype(np.int64)
        on = np.all((ijk >= 0) & (ijk < np.array(self.ids.shape)), axis=1)
        ids = self.ids[tuple(ijk[on].T)]
        return np.unique(ids[ids >= 0])

    def filter_points(
        self,
        values: NDArray[Any],
        image_filter: Callable[[NDArray[Any]], NDArray[Any]],
    ) -> NDArray[Any]:
        """``image_filter`` of per-point ``values`` ((Q,), in id order) laid out on the
        lattice grid, 0 / False in the cells without a point, read back at the points."""
        valid = self.ids >= 0
        grid = np.zeros(self.ids.shape, dtype=values.dtype)
        grid[valid] = values[self.ids[valid]]
        filtered = image_filter(grid)
        out = np.zeros(len(values), dtype=filtered.dtype)
        out[self.ids[valid]] = filtered[valid]
        return out

    def cone_points(
        self, cone: Cone, apexes_mm: NDArray[np.floating], axes: NDArray[np.floating]
    ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Lattice points inside the cone of each pose (exact test; a compiled loop over
        the candidate cells, :func:`~anatomap.planner.kernels.cone_lattice_hits`).

        Returns
        -------
        pose : (K,) int64 — pose index of each hit, non-decreasing.
        ids : (K,) int64 — lattice point id of each hit.
        """
        apexes = np.atleast_2d(np.asarray(apexes_mm, dtype=np.float64))
        axes = np.atleast_2d(np.asarray(axes, dtype=np.float64))
        c, radius = cone.enclosing_ball()
        return cone_lattice_hits(
            self.origin_mm,
            self.spacing_mm,
            self.ids,
            self._ball_offsets(radius),
            apexes,
            axes,
            centre_along_mm=c,
            depth_mm=cone.depth_mm,
            tan2=cone.tan_half_angle**2,
        )

    def incidence(
        self, cone: Cone, apexes_mm: NDArray[np.floating], axes: NDArray[np.floating], n_points: int
    ) -> sparse.csr_matrix:
        """(poses × points) bool incidence of lattice points in each pose's cone."""
        pose, ids = self.cone_points(cone, apexes_mm, axes)
        m = sparse.csr_matrix(
            (np.ones(len(ids), dtype=bool), (pose, ids)), shape=(len(apexes_mm), n_points)
        )
        m.sort_indices()
        return m


def lattice_ball(r: float) -> NDArray[np.bool_]:
    """The lattice offsets within ``r`` cells of the centre (a structuring element)."""
    k = int(np.floor(r + 1e-9))
    g = np.arange(-k, k + 1)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    return np.asarray(x**2 + y**2 + z**2 <= r**2 + 1e-9)
