"""Compiled inner loops (numba): the few per-iteration kernels numpy cannot vectorise
without copying millions of elements.

Each kernel has a plain signature over numpy arrays and computes exactly what its
numpy formulation would (max is exact; the order of floating-point sums is stated where
it matters). Compiled on first use and cached on disk (``cache=True``), so a worker
process pays the compile once per installation.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = ["csr_row_max"]


@njit(cache=True, nogil=True)
def _csr_row_max(
    indptr: NDArray[np.int32], indices: NDArray[np.int32], values: NDArray[np.float64]
) -> NDArray[np.float64]:  # pragma: no cover - compiled
    n = indptr.shape[0] - 1
    out = np.zeros(n)
    for r in range(n):
        a, b = indptr[r], indptr[r + 1]
        if a == b:
            continue
        best = values[indices[a]]
        for k in range(a + 1, b):
            v = values[indices[k]]
            if v > best:
                best = v
        out[r] = best
    return out


def csr_row_max(
    indptr: NDArray[np.integer], indices: NDArray[np.integer], values: NDArray[np.floating]
) -> NDArray[np.float64]:
    """``out[r] = max(values[indices[indptr[r]:indptr[r + 1]]])``, 0 for an empty row.

    The gather-and-reduce of a sparse pattern over a dense vector (numpy would
    materialise ``values[indices]``, one element per stored entry). NaN-free input
    assumed (the max is then exact and order-independent).
    """
    return _csr_row_max(
        np.asarray(indptr), np.asarray(indices), np.ascontiguousarray(values, dtype=np.float64)
    )
