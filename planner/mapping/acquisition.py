"""Expected improvement and the vertex values built from it.

In the style of BoTorch's analytic acquisition functions: a small callable holding its
state (``best_f``, ``xi``), the maths in pure helpers, the spread clamped (``min_std``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.special import ndtr

from anatomap.planner.kernels import cell_incidence, cells_max, csr_row_max, csr_row_max_cells

__all__ = ["CellIncidence", "ExpectedImprovement", "expected_improvement", "vertex_values"]

_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)


def expected_improvement(
    mean: NDArray[np.floating],
    std: NDArray[np.floating],
    best_f: float,
    xi: float = 0.01,
    *,
    min_std: float = 1e-9,
) -> NDArray[np.float64]:
    """Closed-form EI ``(μ − f⁺ − ξ) Φ(Z) + σ φ(Z)``, ``Z = (μ − f⁺ − ξ) / σ``.

    Where ``σ <= min_std`` the point is certain and EI is ``max(μ − f⁺ − ξ, 0)``.
    """
    mean = np.asarray(mean, dtype=np.float64)
    std = np.asarray(std, dtype=np.float64)
    imp = mean - best_f - xi
    out = np.maximum(imp, 0.0)
    ok = std > min_std
    z = imp[ok] / std[ok]
    out[ok] = imp[ok] * ndtr(z) + std[ok] * _INV_SQRT_2PI * np.exp(-0.5 * z * z)
    return np.maximum(out, 0.0)


@dataclass(frozen=True)
class ExpectedImprovement:
    """EI with incumbent ``best_f`` (the current maximum occupancy) and exploration ``xi``."""

    best_f: float
    xi: float = 0.01

    def __call__(self, mean: NDArray[np.floating], std: NDArray[np.floating]) -> NDArray:
        return expected_improvement(mean, std, self.best_f, self.xi)


@dataclass(frozen=True)
class CellIncidence:
    """A vertex → lattice-point incidence split over blocks of the lattice (*cells*).

    Each vertex's cone holds whole cells (all their query points) and some points of
    other cells. A max over the cone is then the max over its whole cells' maxima and
    its other points: exact, and on 2 × 2 × 2 cells of the paper-scale cone incidence
    it reads about 47 % of the entries (the cell maxima cost one pass over the points).
    Built once per world (:attr:`SensingGeometry.incidence_cells`).
    """

    #: Query points by cell: ``cell_points[cell_ptr[c]:cell_ptr[c + 1]]`` (none empty).
    cell_ptr: NDArray[np.int64]
    cell_points: NDArray[np.int64]
    #: Per vertex: the cells its cone holds whole, and its points of the other cells.
    full_ptr: NDArray[np.int64]
    full_cells: NDArray[np.int64]
    rest_ptr: NDArray[np.int64]
    rest_points: NDArray[np.int64]

    @classmethod
    def build(
        cls, incidence: sparse.csr_matrix, point_grid: NDArray[np.integer], cell: int = 2
    ) -> CellIncidence:
        """Split ``incidence`` (N, Q) over ``cell``³ blocks of the lattice; ``point_grid``
        (Q, 3): each query point's integer lattice coordinates."""
        block = np.asarray(point_grid, dtype=np.int64) // int(cell)
        key = np.ravel_multi_index(block.T, tuple(int(x) + 1 for x in block.max(axis=0)))
        _, point_cell = np.unique(key, return_inverse=True)
        point_cell = point_cell.astype(np.int64).ravel()
        n_cells = int(point_cell.max()) + 1 if len(point_cell) else 0
        order = np.argsort(point_cell, kind="stable").astype(np.int64)
        cell_ptr = np.zeros(n_cells + 1, dtype=np.int64)
        cell_ptr[1:] = np.cumsum(np.bincount(point_cell, minlength=n_cells))
        full_ptr, full_cells, rest_ptr, rest_points = cell_incidence(
            incidence.indptr, incidence.indices, point_cell, n_cells
        )
        return cls(cell_ptr, order, full_ptr, full_cells, rest_ptr, rest_points)

    def row_max(
        self, values: NDArray[np.floating], rows: NDArray[np.int64] | None = None
    ) -> NDArray[np.float64]:
        """``max(values)`` over each vertex's cone (0 for an empty cone), for every vertex
        or for ``rows`` only, in their order."""
        cmax = cells_max(self.cell_ptr, self.cell_points, values)
        return csr_row_max_cells(
            self.full_ptr, self.full_cells, cmax, self.rest_ptr, self.rest_points, values, rows
        )


def vertex_values(
    incidence: sparse.csr_matrix | CellIncidence,
    ei: NDArray[np.floating],
    rows: NDArray[np.int64] | None = None,
) -> NDArray[np.float64]:
    """``g(V) = max EI over the query points in V's cone``; 0 for a cone with no points.

    Parameters
    ----------
    incidence : (N, Q) csr — which query points lie in each vertex's cone; or its
        :class:`CellIncidence` split (the same numbers, faster).
    ei : (Q,) float — EI at the query points.
    rows : vertex ids to evaluate (default: all), in their order.
    """
    if isinstance(incidence, CellIncidence):
        return incidence.row_max(ei, rows)
    return csr_row_max(incidence.indptr, incidence.indices, ei, rows)
