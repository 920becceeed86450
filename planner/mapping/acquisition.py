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

from anatomap.planner.kernels import csr_row_max

__all__ = ["ExpectedImprovement", "expected_improvement", "vertex_values"]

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


def vertex_values(incidence: sparse.csr_matrix, ei: NDArray[np.floating]) -> NDArray[np.float64]:
    """``g(V) = max EI over the query points in V's cone``; 0 for a cone with no points.

    Parameters
    ----------
    incidence : (N, Q) csr bool — which query points lie in each vertex's cone.
    ei : (Q,) float — EI at the query points.
    """
    return csr_row_max(incidence.indptr, incidence.indices, ei)
