"""Compiled inner loops (numba): the few per-iteration kernels numpy cannot vectorise
without copying millions of elements.

Each kernel has a plain signature over numpy arrays and computes exactly what its
numpy formulation would (max is exact; the order of floating-point sums is stated where
it matters). Compiled on first use and cached on disk (``cache=True``), so a worker
process pays the compile once per installation.
"""

from __future__ import annotations

import heapq

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = [
    "astar_csr",
    "cone_lattice_hits",
    "csc_columns_matvec",
    "csr_row_max",
    "csr_rows_dot",
    "csr_rows_union",
    "rbf_support",
]


@njit(cache=True, nogil=True)
def _csr_rows_max(
    indptr: NDArray[np.int32],
    indices: NDArray[np.int32],
    values: NDArray[np.float64],
    rows: NDArray[np.int64],
) -> NDArray[np.float64]:  # pragma: no cover - compiled
    out = np.zeros(rows.shape[0])
    for i in range(rows.shape[0]):
        r = rows[i]
        a, b = indptr[r], indptr[r + 1]
        if a == b:
            continue
        best = values[indices[a]]
        for k in range(a + 1, b):
            v = values[indices[k]]
            if v > best:
                best = v
        out[i] = best
    return out


def csr_row_max(
    indptr: NDArray[np.integer],
    indices: NDArray[np.integer],
    values: NDArray[np.floating],
    rows: NDArray[np.integer] | None = None,
) -> NDArray[np.float64]:
    """``out[r] = max(values[indices[indptr[r]:indptr[r + 1]]])``, 0 for an empty row
    (for every row, or for ``rows`` only, in their order).

    The gather-and-reduce of a sparse pattern over a dense vector (numpy would
    materialise ``values[indices]``, one element per stored entry). NaN-free input
    assumed (the max is then exact and order-independent).
    """
    ptr = np.asarray(indptr)
    which = np.arange(len(ptr) - 1) if rows is None else np.asarray(rows, dtype=np.int64)
    return _csr_rows_max(
        ptr, np.asarray(indices), np.ascontiguousarray(values, dtype=np.float64), which
    )


@njit(cache=True, nogil=True)
def _csr_rows_dot(
    indptr: NDArray[np.int32],
    indices: NDArray[np.int32],
    data: NDArray[np.float64],
    rows: NDArray[np.int64],
    x: NDArray[np.float64],
) -> NDArray[np.float64]:  # pragma: no cover - compiled
    out = np.zeros(rows.shape[0])
    for i in range(rows.shape[0]):
        r = rows[i]
        acc = 0.0
        for k in range(indptr[r], indptr[r + 1]):
            acc += data[k] * x[indices[k]]
        out[i] = acc
    return out


def csr_rows_dot(
    indptr: NDArray[np.integer],
    indices: NDArray[np.integer],
    data: NDArray[np.floating],
    rows: NDArray[np.integer],
    x: NDArray[np.floating],
) -> NDArray[np.float64]:
    """``(A @ x)[rows]`` for CSR ``A`` without slicing it: each row's products summed
    in stored order, as scipy's CSR mat-vec sums them."""
    return _csr_rows_dot(
        np.asarray(indptr),
        np.asarray(indices),
        np.ascontiguousarray(data, dtype=np.float64),
        np.asarray(rows, dtype=np.int64),
        np.ascontiguousarray(x, dtype=np.float64),
    )


@njit(cache=True, nogil=True)
def _csr_rows_union(
    indptr: NDArray[np.int32], indices: NDArray[np.int32], rows: NDArray[np.int64], n_cols: int
) -> NDArray[np.int64]:  # pragma: no cover - compiled
    mark = np.zeros(n_cols, dtype=np.bool_)
    count = 0
    for i in range(rows.shape[0]):
        r = rows[i]
        for k in range(indptr[r], indptr[r + 1]):
            c = indices[k]
            if not mark[c]:
                mark[c] = True
                count += 1
    out = np.empty(count, dtype=np.int64)
    j = 0
    for c in range(n_cols):
        if mark[c]:
            out[j] = c
            j += 1
    return out


def csr_rows_union(
    indptr: NDArray[np.integer],
    indices: NDArray[np.integer],
    rows: NDArray[np.integer] | list[int],
    n_cols: int,
) -> NDArray[np.int64]:
    """The sorted distinct column ids stored in ``rows`` of a CSR pattern (for a CSC
    matrix: the distinct row ids of some columns)."""
    return _csr_rows_union(
        np.asarray(indptr), np.asarray(indices), np.asarray(rows, dtype=np.int64), int(n_cols)
    )


@njit(cache=True, nogil=True)
def _csc_columns_matvec(
    indptr: NDArray[np.int32],
    indices: NDArray[np.int32],
    data: NDArray[np.float64],
    cols: NDArray[np.int64],
    x: NDArray[np.float64],
    n_rows: int,
) -> NDArray[np.float64]:  # pragma: no cover - compiled
    out = np.zeros(n_rows)
    for i in range(cols.shape[0]):
        c = cols[i]
        xc = x[i]
        for k in range(indptr[c], indptr[c + 1]):
            out[indices[k]] += data[k] * xc
    return out


def csc_columns_matvec(
    indptr: NDArray[np.integer],
    indices: NDArray[np.integer],
    data: NDArray[np.floating],
    cols: NDArray[np.integer],
    x: NDArray[np.floating],
    n_rows: int,
) -> NDArray[np.float64]:
    """``A[:, cols] @ x`` for CSC ``A`` without slicing it (accumulated column by
    column, in the order of ``cols``, as scipy's CSC mat-vec accumulates)."""
    return _csc_columns_matvec(
        np.asarray(indptr),
        np.asarray(indices),
        np.ascontiguousarray(data, dtype=np.float64),
        np.asarray(cols, dtype=np.int64),
        np.ascontiguousarray(x, dtype=np.float64),
        int(n_rows),
    )


@njit(cache=True, nogil=True)
def _cone_lattice_hits(
    origin: NDArray[np.float64],
    spacing: float,
    ids: NDArray[np.int64],
    shape: NDArray[np.int64],
    offsets: NDArray[np.int64],
    apexes: NDArray[np.float64],
    axes: NDArray[np.float64],
    centre_along: float,
    depth: float,
    tan2: float,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:  # pragma: no cover - compiled
    n_pose = apexes.shape[0]
    n_off = offsets.shape[0]
    pose_out = np.empty(n_pose * n_off, dtype=np.int64)
    id_out = np.empty(n_pose * n_off, dtype=np.int64)
    k = 0
    s1 = shape[1] * shape[2]
    s2 = shape[2]
    for b in range(n_pose):
        a0, a1, a2 = apexes[b, 0], apexes[b, 1], apexes[b, 2]
        x0, x1, x2 = axes[b, 0], axes[b, 1], axes[b, 2]
        c0 = np.rint((a0 + centre_along * x0 - origin[0]) / spacing)
        c1 = np.rint((a1 + centre_along * x1 - origin[1]) / spacing)
        c2 = np.rint((a2 + centre_along * x2 - origin[2]) / spacing)
        for s in range(n_off):
            i = np.int64(c0) + offsets[s, 0]
            j = np.int64(c1) + offsets[s, 1]
            m = np.int64(c2) + offsets[s, 2]
            if i < 0 or j < 0 or m < 0 or i >= shape[0] or j >= shape[1] or m >= shape[2]:
                continue
            v0 = origin[0] + i * spacing - a0
            v1 = origin[1] + j * spacing - a1
            v2 = origin[2] + m * spacing - a2
            t = v0 * x0 + v1 * x1 + v2 * x2
            if t < 0.0 or t > depth:
                continue
            r2 = (v0 * v0 + v1 * v1 + v2 * v2) - t * t
            if r2 > t * t * tan2 + 1e-9:
                continue
            q = ids[i * s1 + j * s2 + m]
            if q < 0:
                continue
            pose_out[k] = b
            id_out[k] = q
            k += 1
    return pose_out[:k].copy(), id_out[:k].copy()


def cone_lattice_hits(
    origin_mm: NDArray[np.floating],
    spacing_mm: float,
    ids: NDArray[np.integer],
    offsets: NDArray[np.integer],
    apexes_mm: NDArray[np.floating],
    axes: NDArray[np.floating],
    *,
    centre_along_mm: float,
    depth_mm: float,
    tan2: float,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Lattice points inside a cone at each pose: ``(pose, id)`` of every hit, by pose
    and then by ``offsets`` order (the candidate cells about the cone's enclosing-ball
    centre, rounded to the lattice). The exact test of
    :meth:`anatomap.planner.geometry.cone.Cone.contains` (``0 ≤ t ≤ depth``,
    ``r² ≤ t² tan² + 1e-9``)."""
    return _cone_lattice_hits(
        np.ascontiguousarray(origin_mm, dtype=np.float64),
        float(spacing_mm),
        np.ascontiguousarray(ids, dtype=np.int64).ravel(),
        np.asarray(ids.shape, dtype=np.int64),
        np.ascontiguousarray(offsets, dtype=np.int64),
        np.ascontiguousarray(apexes_mm, dtype=np.float64),
        np.ascontiguousarray(axes, dtype=np.float64),
        float(centre_along_mm),
        float(depth_mm),
        float(tan2),
    )


@njit(cache=True, nogil=True)
def _astar_csr(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int64],
    edge_of: NDArray[np.int64],
    weights: NDArray[np.float64],
    heuristic: NDArray[np.float64],
    source: int,
    target: int,
) -> NDArray[np.int64]:  # pragma: no cover - compiled
    n = indptr.shape[0] - 1
    enqueued = np.full(n, np.inf)
    has_enq = np.zeros(n, dtype=np.bool_)
    explored = np.full(n, -2, dtype=np.int64)  # parent once explored; -2: not yet
    queue = [(heuristic[source], 0, source, 0.0, -1)]
    counter = 1
    enqueued[source] = 0.0
    has_enq[source] = True
    while len(queue) > 0:
        item = heapq.heappop(queue)
        u, dist, parent = item[2], item[3], item[4]
        if u == target:
            path = [u]
            node = parent
            while node != -1:
                path.append(node)
                node = explored[node]
            out = np.empty(len(path), dtype=np.int64)
            for k in range(len(path)):
                out[k] = path[len(path) - 1 - k]
            return out
        if explored[u] != -2:
            if explored[u] == -1:  # the source is never re-expanded
                continue
            if enqueued[u] < dist:
                continue
        explored[u] = parent
        for slot in range(indptr[u], indptr[u + 1]):
            v = indices[slot]
            ncost = dist + weights[edge_of[slot]]
            if has_enq[v] and enqueued[v] <= ncost:
                continue
            enqueued[v] = ncost
            has_enq[v] = True
            heapq.heappush(queue, (ncost + heuristic[v], counter, v, ncost, u))
            counter += 1
    return np.zeros(0, dtype=np.int64)


def astar_csr(
    indptr: NDArray[np.integer],
    indices: NDArray[np.integer],
    edge_of: NDArray[np.integer],
    weights: NDArray[np.floating],
    heuristic: NDArray[np.floating],
    source: int,
    target: int,
) -> NDArray[np.int64]:
    """A* over a CSR graph whose slots map to undirected edge ids (``edge_of``):
    the same search, heap order (f, insertion counter) and tie-breaking as
    :func:`anatomap.planner.search.astar`, so the same path. Empty when unreachable."""
    return _astar_csr(
        np.asarray(indptr, dtype=np.int64),
        np.asarray(indices, dtype=np.int64),
        np.asarray(edge_of, dtype=np.int64),
        np.ascontiguousarray(weights, dtype=np.float64),
        np.ascontiguousarray(heuristic, dtype=np.float64),
        int(source),
        int(target),
    )


@njit(cache=True, nogil=True)
def _rbf_support(
    points: NDArray[np.float64],
    base: NDArray[np.int64],
    offsets: NDArray[np.int64],
    box_min: NDArray[np.float64],
    spacing: NDArray[np.float64],
    shape: NDArray[np.int64],
    cut2: float,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:  # pragma: no cover
    n = points.shape[0]
    n_off = offsets.shape[0]
    cap = 64 * n + 16
    rows = np.empty(cap, dtype=np.int64)
    cols = np.empty(cap, dtype=np.int64)
    d2s = np.empty(cap, dtype=np.float64)
    k = 0
    s1 = shape[1] * shape[2]
    s2 = shape[2]
    for p in range(n):
        for o in range(n_off):
            i = base[p, 0] + offsets[o, 0]
            j = base[p, 1] + offsets[o, 1]
            m = base[p, 2] + offsets[o, 2]
            if i < 0 or j < 0 or m < 0 or i >= shape[0] or j >= shape[1] or m >= shape[2]:
                continue
            e0 = (box_min[0] + i * spacing[0]) - points[p, 0]
            e1 = (box_min[1] + j * spacing[1]) - points[p, 1]
            e2 = (box_min[2] + m * spacing[2]) - points[p, 2]
            d2 = e0 * e0 + e1 * e1 + e2 * e2
            if d2 > cut2:
                continue
            if k == cap:
                cap *= 2
                rows = _grow_i(rows, cap)
                cols = _grow_i(cols, cap)
                d2s = _grow_f(d2s, cap)
            rows[k] = p
            cols[k] = i * s1 + j * s2 + m
            d2s[k] = d2
            k += 1
    return rows[:k].copy(), cols[:k].copy(), d2s[:k].copy()


@njit(cache=True, nogil=True)
def _grow_i(a: NDArray[np.int64], cap: int) -> NDArray[np.int64]:  # pragma: no cover
    out = np.empty(cap, dtype=np.int64)
    out[: a.shape[0]] = a
    return out


@njit(cache=True, nogil=True)
def _grow_f(a: NDArray[np.float64], cap: int) -> NDArray[np.float64]:  # pragma: no cover
    out = np.empty(cap, dtype=np.float64)
    out[: a.shape[0]] = a
    return out


def rbf_support(
    points_mm: NDArray[np.floating],
    base: NDArray[np.integer],
    offsets: NDArray[np.integer],
    box_min_mm: NDArray[np.floating],
    spacing_mm: NDArray[np.floating],
    shape: tuple[int, ...],
    cut_mm: float,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """The hinges within ``cut_mm`` of each point: ``(row, hinge id, squared distance)``
    by point, then by ``offsets`` order (hinge-grid offsets about each point's nearest
    hinge ``base``), with the squared distance summed over the axes in order — the
    support of the Hilbert map's truncated RBF features."""
    return _rbf_support(
        np.ascontiguousarray(points_mm, dtype=np.float64),
        np.ascontiguousarray(base, dtype=np.int64),
        np.ascontiguousarray(offsets, dtype=np.int64),
        np.ascontiguousarray(box_min_mm, dtype=np.float64),
        np.ascontiguousarray(spacing_mm, dtype=np.float64),
        np.asarray(shape, dtype=np.int64),
        float(cut_mm) * float(cut_mm),
    )
