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
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.spatial import cKDTree

from planner.errors import ConfigError

__all__ = ["Cone"]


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
        c = np.concatenate(cols) if cols else np.zeros(0, np.int64)
        data = np.ones(len(r), dtype=bool)
        return sparse.csr_matrix((data, (r, c)), shape=(len(apexes_mm), len(points_mm)))
