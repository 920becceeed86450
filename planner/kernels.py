"""Compiled inner loops (numba): the few per-iteration kernels numpy cannot vectorise
without copying millions of elements.

Each kernel has a plain signature over numpy arrays and computes exactly what its
numpy formulation would (max is exact; the order of floating-point sums is stated where
it matters). Compiled on first use and cached on disk (``cache=True``), so a worker
process pays the compile once per installation.
"""

from __future__ import annotations

import heapq
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = [
    "astar_csr",
    "cell_incidence",
    "cells_max",
    "chunk_candidates",
    "cone_lattice_hits",
    "cone_point_hits",
    "csc_columns_matvec",
    "csr_add_block",
    "csr_block",
    "csr_matmat",
    "csr_matvec",
    "csr_plus_csr",
    "csr_row_max",
    "csr_row_max_cells",
    "csr_rows_dot",
    "csr_rows_union",
    "csr_scatter_add_block",
    "first_looks",
    "pcg_csr",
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
def _cell_incidence(
    indptr: NDArray[np.int32],
    indices: NDArray[np.int32],
    point_cell: NDArray[np.int64],
    cell_size: NDArray[np.int64],
) -> tuple[
    NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]
]:  # pragma: no cover - compiled
    n_rows = indptr.shape[0] - 1
    nnz = indices.shape[0]
    count = np.zeros(cell_size.shape[0], dtype=np.int64)
    taken = np.zeros(cell_size.shape[0], dtype=np.bool_)
    full_ptr = np.zeros(n_rows + 1, dtype=np.int64)
    rest_ptr = np.zeros(n_rows + 1, dtype=np.int64)
    full = np.empty(nnz, dtype=np.int64)
    rest = np.empty(nnz, dtype=np.int64)
    nf = 0
    nr = 0
    for r in range(n_rows):
        a, b = indptr[r], indptr[r + 1]
        for k in range(a, b):
            count[point_cell[indices[k]]] += 1
        for k in range(a, b):
            p = indices[k]
            c = point_cell[p]
            if count[c] == cell_size[c]:
                if not taken[c]:
                    taken[c] = True
                    full[nf] = c
                    nf += 1
            else:
                rest[nr] = p
                nr += 1
        for k in range(a, b):
            c = point_cell[indices[k]]
            count[c] = 0
            taken[c] = False
        full_ptr[r + 1] = nf
        rest_ptr[r + 1] = nr
    return full_ptr, full[:nf].copy(), rest_ptr, rest[:nr].copy()


def cell_incidence(
    indptr: NDArray[np.integer],
    indices: NDArray[np.integer],
    point_cell: NDArray[np.integer],
    n_cells: int,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Split each row of a CSR pattern over points into the *cells* it covers whole and
    the points it holds of the other cells: ``(full_ptr, full_cells, rest_ptr,
    rest_points)``, two CSR patterns with the rows of the input (``point_cell``: each
    point's cell, ``0 … n_cells − 1``). A row's points are exactly the points of its
    full cells plus its rest points (rows must not repeat a point)."""
    cell = np.asarray(point_cell, dtype=np.int64)
    size = np.bincount(cell, minlength=int(n_cells)).astype(np.int64)
    return _cell_incidence(np.asarray(indptr), np.asarray(indices), cell, size)


@njit(cache=True, nogil=True)
def _cells_max(
    cell_ptr: NDArray[np.int64], cell_points: NDArray[np.int64], values: NDArray[np.float64]
) -> NDArray[np.float64]:  # pragma: no cover - compiled
    n = cell_ptr.shape[0] - 1
    out = np.empty(n)
    for c in range(n):
        a, b = cell_ptr[c], cell_ptr[c + 1]
        best = values[cell_points[a]]
        for k in range(a + 1, b):
            v = values[cell_points[k]]
            if v > best:
                best = v
        out[c] = best
    return out


def cells_max(
    cell_ptr: NDArray[np.integer], cell_points: NDArray[np.integer], values: NDArray[np.floating]
) -> NDArray[np.float64]:
    """The max of ``values`` over each cell's points (cells as a CSR pattern; none
    empty)."""
    return _cells_max(
        np.asarray(cell_ptr, dtype=np.int64),
        np.asarray(cell_points, dtype=np.int64),
        np.ascontiguousarray(values, dtype=np.float64),
    )


@njit(cache=True, nogil=True)
def _csr_row_max_cells(
    full_ptr: NDArray[np.int64],
    full_cells: NDArray[np.int64],
    cell_max: NDArray[np.float64],
    rest_ptr: NDArray[np.int64],
    rest_points: NDArray[np.int64],
    values: NDArray[np.float64],
    rows: NDArray[np.int64],
) -> NDArray[np.float64]:  # pragma: no cover - compiled
    out = np.zeros(rows.shape[0])
    for i in range(rows.shape[0]):
        r = rows[i]
        a, b = full_ptr[r], full_ptr[r + 1]
        c, d = rest_ptr[r], rest_ptr[r + 1]
        if a < b:
            best = cell_max[full_cells[a]]
            a += 1
        elif c < d:
            best = values[rest_points[c]]
            c += 1
        else:
            continue
        for k in range(a, b):
            v = cell_max[full_cells[k]]
            if v > best:
                best = v
        for k in range(c, d):
            v = values[rest_points[k]]
            if v > best:
                best = v
        out[i] = best
    return out


def csr_row_max_cells(
    full_ptr: NDArray[np.int64],
    full_cells: NDArray[np.int64],
    cell_max: NDArray[np.float64],
    rest_ptr: NDArray[np.int64],
    rest_points: NDArray[np.int64],
    values: NDArray[np.floating],
    rows: NDArray[np.integer] | None = None,
) -> NDArray[np.float64]:
    """:func:`csr_row_max` of a pattern split by :func:`cell_incidence`: each row's max
    over its full cells' maxima (``cell_max``, from :func:`cells_max` of the same
    ``values``) and its rest points — the same numbers (a max is exact in any order),
    reading about half the entries on a 2 × 2 × 2 split of a cone incidence."""
    which = np.arange(len(full_ptr) - 1) if rows is None else np.asarray(rows, dtype=np.int64)
    return _csr_row_max_cells(
        full_ptr,
        full_cells,
        np.ascontiguousarray(cell_max, dtype=np.float64),
        rest_ptr,
        rest_points,
        np.ascontiguousarray(values, dtype=np.float64),
        which,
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


# ---------------------------------------------------------------------------------------
# Sparse products and sums in scipy's own order (``scipy.sparse._sparsetools``), so the
# local map update can drop scipy's per-call overhead and keep every bit of its results.


@njit(cache=True, nogil=True)
def _csr_matmat(
    n_col: int,
    ap: NDArray[np.int64],
    aj: NDArray[np.int64],
    ax: NDArray[np.float64],
    bp: NDArray[np.int64],
    bj: NDArray[np.int64],
    bx: NDArray[np.float64],
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:  # pragma: no cover
    n_row = ap.shape[0] - 1
    bound = 0
    for jj in range(ap[n_row]):
        j = aj[jj]
        bound += bp[j + 1] - bp[j]
    cp = np.zeros(n_row + 1, dtype=np.int64)
    cj = np.empty(bound, dtype=np.int64)
    cx = np.empty(bound, dtype=np.float64)
    nxt = np.full(n_col, -1, dtype=np.int64)
    sums = np.zeros(n_col)
    nnz = 0
    for i in range(n_row):
        head = -2
        length = 0
        for jj in range(ap[i], ap[i + 1]):
            j = aj[jj]
            v = ax[jj]
            for kk in range(bp[j], bp[j + 1]):
                k = bj[kk]
                sums[k] += v * bx[kk]
                if nxt[k] == -1:
                    nxt[k] = head
                    head = k
                    length += 1
        for _ in range(length):
            if sums[head] != 0:
                cj[nnz] = head
                cx[nnz] = sums[head]
                nnz += 1
            temp = head
            head = nxt[head]
            nxt[temp] = -1
            sums[temp] = 0.0
        cp[i + 1] = nnz
    return cp, cj[:nnz].copy(), cx[:nnz].copy()


def csr_matmat(
    a: tuple[NDArray[np.integer], NDArray[np.integer], NDArray[np.floating]],
    b: tuple[NDArray[np.integer], NDArray[np.integer], NDArray[np.floating]],
    n_col: int,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """``A @ B`` of CSR ``(indptr, indices, data)`` triples, as scipy's ``csr_matmat``
    computes it: the same sums in the same order, the same (unsorted) column order per
    row, exact zeros dropped. Returns the product's ``(indptr, indices, data)``."""
    return _csr_matmat(int(n_col), *_triple(a), *_triple(b))


@njit(cache=True, nogil=True)
def _canonical(p: NDArray[np.int64], j: NDArray[np.int64]) -> bool:  # pragma: no cover
    for i in range(p.shape[0] - 1):
        if p[i] > p[i + 1]:
            return False
        for jj in range(p[i] + 1, p[i + 1]):
            if j[jj] <= j[jj - 1]:
                return False
    return True


@njit(cache=True, nogil=True)
def _csr_plus_csr(
    skip_zeros: bool,
    n_col: int,
    ap: NDArray[np.int64],
    aj: NDArray[np.int64],
    ax: NDArray[np.float64],
    bp: NDArray[np.int64],
    bj: NDArray[np.int64],
    bx: NDArray[np.float64],
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:  # pragma: no cover
    n_row = ap.shape[0] - 1
    size = ap[n_row] + bp[n_row]
    cp = np.zeros(n_row + 1, dtype=np.int64)
    cj = np.empty(size, dtype=np.int64)
    cx = np.empty(size, dtype=np.float64)
    nnz = 0
    if _canonical(ap, aj) and _canonical(bp, bj):
        for i in range(n_row):
            a, a_end, b, b_end = ap[i], ap[i + 1], bp[i], bp[i + 1]
            while a < a_end and b < b_end:
                if aj[a] == bj[b]:
                    r = ax[a] + bx[b]
                    col = aj[a]
                    a += 1
                    b += 1
                elif aj[a] < bj[b]:
                    r = ax[a] + 0.0
                    col = aj[a]
                    a += 1
                else:
                    r = 0.0 + bx[b]
                    col = bj[b]
                    b += 1
                if r != 0:
                    cj[nnz] = col
                    cx[nnz] = r
                    nnz += 1
            while a < a_end:
                r = ax[a] + 0.0
                if r != 0:
                    cj[nnz] = aj[a]
                    cx[nnz] = r
                    nnz += 1
                a += 1
            while b < b_end:
                r = 0.0 + bx[b]
                if r != 0:
                    cj[nnz] = bj[b]
                    cx[nnz] = r
                    nnz += 1
                b += 1
            cp[i + 1] = nnz
    else:
        nxt = np.full(n_col, -1, dtype=np.int64)
        a_row = np.zeros(n_col)
        b_row = np.zeros(n_col)
        for i in range(n_row):
            head = -2
            length = 0
            for jj in range(ap[i], ap[i + 1]):
                j = aj[jj]
                if skip_zeros and ax[jj] == 0:
                    continue
                a_row[j] += ax[jj]
                if nxt[j] == -1:
                    nxt[j] = head
                    head = j
                    length += 1
            for jj in range(bp[i], bp[i + 1]):
                j = bj[jj]
                b_row[j] += bx[jj]
                if nxt[j] == -1:
                    nxt[j] = head
                    head = j
                    length += 1
            for _ in range(length):
                r = a_row[head] + b_row[head]
                if r != 0:
                    cj[nnz] = head
                    cx[nnz] = r
                    nnz += 1
                temp = head
                head = nxt[head]
                nxt[temp] = -1
                a_row[temp] = 0.0
                b_row[temp] = 0.0
            cp[i + 1] = nnz
    return cp, cj[:nnz].copy(), cx[:nnz].copy()


def csr_plus_csr(
    a: tuple[NDArray[np.integer], NDArray[np.integer], NDArray[np.floating]],
    b: tuple[NDArray[np.integer], NDArray[np.integer], NDArray[np.floating]],
    n_col: int,
    *,
    skip_zeros: bool = False,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """``A + B`` of CSR triples of one shape, as scipy's ``csr_plus_csr``: a sorted merge
    when both are canonical (sorted, no duplicates), else its linked-list order; exact
    zeros dropped. ``skip_zeros``: ``A``'s explicit zeros count as absent entries (the
    result is then scipy's for ``A`` without them, order included)."""
    return _csr_plus_csr(bool(skip_zeros), int(n_col), *_triple(a), *_triple(b))


@njit(cache=True, nogil=True)
def _csr_block(
    p: NDArray[np.int64],
    j: NDArray[np.int64],
    x: NDArray[np.float64],
    block: NDArray[np.int64],
    slot: NDArray[np.int64],
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:  # pragma: no cover
    k = block.shape[0]
    size = 0
    for i in range(k):
        size += p[block[i] + 1] - p[block[i]]
    bp = np.zeros(k + 1, dtype=np.int64)
    bj = np.empty(size, dtype=np.int64)
    bx = np.empty(size, dtype=np.float64)
    nnz = 0
    for i in range(k):
        r = block[i]
        for jj in range(p[r], p[r + 1]):
            s = slot[j[jj]]
            if s >= 0:
                bj[nnz] = s
                bx[nnz] = x[jj]
                nnz += 1
        bp[i + 1] = nnz
    return bp, bj[:nnz].copy(), bx[:nnz].copy()


def csr_block(
    a: tuple[NDArray[np.integer], NDArray[np.integer], NDArray[np.floating]],
    block: NDArray[np.int64],
    slot: NDArray[np.int64],
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """``A[block][:, block]`` of a canonical CSR triple (``block`` sorted ascending,
    ``slot[c]`` the position of column ``c`` in ``block``, −1 outside it): canonical,
    as scipy's fancy indexing gives it."""
    return _csr_block(*_triple(a), np.asarray(block, dtype=np.int64), slot)


@njit(cache=True, nogil=True)
def _csr_add_block(
    p: NDArray[np.int64],
    j: NDArray[np.int64],
    x: NDArray[np.float64],
    gp: NDArray[np.int64],
    gj: NDArray[np.int64],
    gx: NDArray[np.float64],
    block: NDArray[np.int64],
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:  # pragma: no cover
    n_row = p.shape[0] - 1
    k = block.shape[0]
    size = p[n_row] + gp[k]
    cp = np.zeros(n_row + 1, dtype=np.int64)
    cj = np.empty(size, dtype=np.int64)
    cx = np.empty(size, dtype=np.float64)
    nnz = 0
    bi = 0
    for i in range(n_row):
        a, a_end = p[i], p[i + 1]
        if bi < k and block[bi] == i:
            g0, g1 = gp[bi], gp[bi + 1]
            order = np.argsort(gj[g0:g1])
            b, b_end = 0, g1 - g0
            bi += 1
        else:
            order = np.zeros(0, dtype=np.int64)
            g0, b, b_end = 0, 0, 0
        while a < a_end and b < b_end:
            gcol = block[gj[g0 + order[b]]]
            if j[a] == gcol:
                r = x[a] + gx[g0 + order[b]]
                col = j[a]
                a += 1
                b += 1
            elif j[a] < gcol:
                r = x[a] + 0.0
                col = j[a]
                a += 1
            else:
                r = 0.0 + gx[g0 + order[b]]
                col = gcol
                b += 1
            if r != 0:
                cj[nnz] = col
                cx[nnz] = r
                nnz += 1
        while a < a_end:
            r = x[a] + 0.0
            if r != 0:
                cj[nnz] = j[a]
                cx[nnz] = r
                nnz += 1
            a += 1
        while b < b_end:
            r = 0.0 + gx[g0 + order[b]]
            if r != 0:
                cj[nnz] = block[gj[g0 + order[b]]]
                cx[nnz] = r
                nnz += 1
            b += 1
        cp[i + 1] = nnz
    return cp, cj[:nnz].copy(), cx[:nnz].copy()


def csr_add_block(
    a: tuple[NDArray[np.integer], NDArray[np.integer], NDArray[np.floating]],
    gain: tuple[NDArray[np.integer], NDArray[np.integer], NDArray[np.floating]],
    block: NDArray[np.int64],
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """``A + E`` for canonical CSR ``A`` (M × M) and ``E`` the (k × k) CSR ``gain``
    embedded at rows and columns ``block`` (sorted, distinct; ``gain``'s columns in
    any order, no duplicates): what scipy gives for ``A + csr_matrix((g.data,
    (block[g.row], block[g.col])))`` — a canonical result, zeros dropped."""
    return _csr_add_block(*_triple(a), *_triple(gain), np.asarray(block, dtype=np.int64))


def _triple(
    m: tuple[NDArray[np.integer], NDArray[np.integer], NDArray[np.floating]],
) -> tuple[Any, Any, NDArray[np.float64]]:
    p, j, x = m  # integer arrays as they are (int32 or int64: compiled per type)
    return (np.asarray(p), np.asarray(j), np.ascontiguousarray(x, dtype=np.float64))


@njit(cache=True, nogil=True)
def _csr_scatter_add_block(
    p: NDArray[np.int64],
    j: NDArray[np.int64],
    x: NDArray[np.float64],
    gp: NDArray[np.int64],
    gj: NDArray[np.int64],
    gx: NDArray[np.float64],
    block: NDArray[np.int64],
    where: NDArray[np.int64],
) -> bool:  # pragma: no cover - compiled
    k = block.shape[0]
    for i in range(k):  # first check that the pattern holds every entry
        r = block[i]
        for jj in range(p[r], p[r + 1]):
            where[j[jj]] = jj
        ok = True
        for g in range(gp[i], gp[i + 1]):
            if where[block[gj[g]]] < 0:
                ok = False
                break
        for jj in range(p[r], p[r + 1]):
            where[j[jj]] = -1
        if not ok:
            return False
    for i in range(k):
        r = block[i]
        for jj in range(p[r], p[r + 1]):
            where[j[jj]] = jj
        for g in range(gp[i], gp[i + 1]):
            x[where[block[gj[g]]]] += gx[g]
        for jj in range(p[r], p[r + 1]):
            where[j[jj]] = -1
    return True


def csr_scatter_add_block(
    a: tuple[NDArray[np.integer], NDArray[np.integer], NDArray[np.floating]],
    gain: tuple[NDArray[np.integer], NDArray[np.integer], NDArray[np.floating]],
    block: NDArray[np.int64],
    where: NDArray[np.int64],
) -> bool:
    """In place, ``A.data += E`` for ``E`` the (k × k) CSR ``gain`` embedded at rows and
    columns ``block``, when ``A``'s pattern (kept with explicit zeros) holds every entry
    of ``E``; False (``A`` untouched) when it does not. ``where``: scratch, −1 over
    ``A``'s columns, left so. Each entry is ``a + g`` — with :func:`csr_add_block` the
    same numbers; only absent entries stay as explicit zeros, which
    :func:`csr_plus_csr` (``skip_zeros``) then reads as absent."""
    p, jx, x = a
    if x.dtype != np.float64 or not x.flags.c_contiguous:
        raise ValueError("csr_scatter_add_block updates float64 data in place")
    data: Any = x
    return bool(
        _csr_scatter_add_block(np.asarray(p), np.asarray(jx), data, *_triple(gain), block, where)
    )


@njit(cache=True, nogil=True)
def _matvec(
    indptr: NDArray[np.int64], indices: NDArray[np.int64], data: NDArray[np.float64], x: NDArray
) -> NDArray[np.float64]:  # pragma: no cover - compiled
    n = indptr.shape[0] - 1
    out = np.zeros(n)
    for i in range(n):
        acc = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            acc += data[k] * x[indices[k]]
        out[i] = acc
    return out


def csr_matvec(
    a: tuple[NDArray[np.integer], NDArray[np.integer], NDArray[np.floating]],
    x: NDArray[np.floating],
) -> NDArray[np.float64]:
    """``A @ x`` of a CSR triple, each row summed in stored order from 0, as scipy's
    ``csr_matvec``."""
    out: NDArray[np.float64] = _matvec(*_triple(a), np.ascontiguousarray(x, dtype=np.float64))
    return out


@njit(cache=True, nogil=True)
def _pcg_csr(
    indptr: NDArray[np.int64],
    indices: NDArray[np.int64],
    data: NDArray[np.float64],
    b: NDArray[np.float64],
    x0: NDArray[np.float64],
    m_inv: NDArray[np.float64],
    atol: float,
    maxiter: int,
) -> NDArray[np.float64]:  # pragma: no cover - compiled
    x = x0.copy()
    r = b - _matvec(indptr, indices, data, x)
    tol2 = atol * atol
    if np.dot(r, r) <= tol2:
        return x
    z = m_inv * r
    p = z.copy()
    rz = np.dot(r, z)
    for _ in range(maxiter):
        ap = _matvec(indptr, indices, data, p)
        alpha = rz / np.dot(p, ap)
        for i in range(x.shape[0]):
            x[i] += alpha * p[i]
        for i in range(r.shape[0]):
            r[i] -= alpha * ap[i]
        if np.dot(r, r) <= tol2:
            break
        z = m_inv * r
        rz_new = np.dot(r, z)
        beta = rz_new / rz
        for i in range(p.shape[0]):
            p[i] *= beta
        for i in range(p.shape[0]):
            p[i] += z[i]
        rz = rz_new
    return x


def pcg_csr(
    a: tuple[NDArray[np.integer], NDArray[np.integer], NDArray[np.floating]],
    b: NDArray[np.floating],
    x0: NDArray[np.floating],
    m_inv: NDArray[np.floating],
    atol: float,
    maxiter: int,
) -> NDArray[np.float64]:
    """Jacobi-preconditioned conjugate gradients for the SPD CSR triple ``a`` from
    ``x0`` until ``‖b − a x‖ ≤ atol``: the operations of the map's former Python loop
    (kept as the reference in ``tests/planner/test_kernels.py``) in one compiled loop —
    its mat-vecs in scipy's order, its dot products by the same BLAS ``ddot``, the
    element-wise updates rounded as numpy rounds them."""
    f = np.float64
    return _pcg_csr(
        *_triple(a),
        np.ascontiguousarray(b, dtype=f),
        np.ascontiguousarray(x0, dtype=f),
        np.ascontiguousarray(m_inv, dtype=f),
        float(atol),
        int(maxiter),
    )


@njit(cache=True, nogil=True)
def _cone_point_hits(
    points: NDArray[np.float64],
    cand: NDArray[np.int64],
    apexes: NDArray[np.float64],
    axes: NDArray[np.float64],
    depth: float,
    tan_half: float,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:  # pragma: no cover - compiled
    n_pose = apexes.shape[0]
    ptr = np.zeros(n_pose + 1, dtype=np.int64)
    out = np.empty(n_pose * cand.shape[0], dtype=np.int64)
    k = 0
    for b in range(n_pose):
        a0, a1, a2 = apexes[b, 0], apexes[b, 1], apexes[b, 2]
        x0, x1, x2 = axes[b, 0], axes[b, 1], axes[b, 2]
        for i in range(cand.shape[0]):
            c = cand[i]
            v0 = points[c, 0] - a0
            v1 = points[c, 1] - a1
            v2 = points[c, 2] - a2
            t = v0 * x0 + v1 * x1 + v2 * x2
            if t < 0.0 or t > depth:
                continue
            lim = t * tan_half
            if (v0 * v0 + v1 * v1 + v2 * v2) - t * t <= lim * lim + 1e-9:
                out[k] = c
                k += 1
        ptr[b + 1] = k
    return ptr, out[:k].copy()


def cone_point_hits(
    points_mm: NDArray[np.floating],
    candidates: NDArray[np.integer],
    apexes_mm: NDArray[np.floating],
    axes: NDArray[np.floating],
    *,
    depth_mm: float,
    tan_half_angle: float,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Which ``candidates`` (ids into ``points_mm``) lie in the cone at each pose:
    ``(ptr, ids)``, pose ``k``'s ids ``ids[ptr[k]:ptr[k + 1]]`` in the candidates' order.
    The test of :meth:`anatomap.planner.geometry.cone.Cone.contains` (``0 ≤ t ≤ depth``,
    ``|v|² − t² ≤ (t tan)² + 1e-9``), one compiled pass over poses × candidates."""
    return _cone_point_hits(
        np.ascontiguousarray(points_mm, dtype=np.float64),
        np.ascontiguousarray(candidates, dtype=np.int64),
        np.ascontiguousarray(apexes_mm, dtype=np.float64),
        np.ascontiguousarray(axes, dtype=np.float64),
        float(depth_mm),
        float(tan_half_angle),
    )


@njit(cache=True, nogil=True)
def _chunk_candidates(
    ptr: NDArray[np.int64],
    ids: NDArray[np.int64],
    centres: NDArray[np.float64],
    radii: NDArray[np.float64],
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    reach: float,
) -> NDArray[np.int64]:  # pragma: no cover - compiled
    d0, d1, d2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    dd = d0 * d0 + d1 * d1 + d2 * d2
    n = 0
    take = np.zeros(centres.shape[0], dtype=np.bool_)
    for c in range(centres.shape[0]):
        e0, e1, e2 = centres[c, 0] - a[0], centres[c, 1] - a[1], centres[c, 2] - a[2]
        t = 0.0 if dd == 0.0 else min(1.0, max(0.0, (e0 * d0 + e1 * d1 + e2 * d2) / dd))
        g0, g1, g2 = e0 - t * d0, e1 - t * d1, e2 - t * d2
        lim = reach + radii[c] + 1e-6
        if g0 * g0 + g1 * g1 + g2 * g2 <= lim * lim:
            take[c] = True
            n += ptr[c + 1] - ptr[c]
    out = np.empty(n, dtype=np.int64)
    k = 0
    for c in range(centres.shape[0]):
        if take[c]:
            for j in range(ptr[c], ptr[c + 1]):
                out[k] = ids[j]
                k += 1
    out.sort()
    return out


def chunk_candidates(
    ptr: NDArray[np.int64],
    ids: NDArray[np.int64],
    centres: NDArray[np.float64],
    radii: NDArray[np.float64],
    a: NDArray[np.floating],
    b: NDArray[np.floating],
    reach_mm: float,
) -> NDArray[np.int64]:
    """The ids (sorted) of the point chunks — chunk ``c``: ``ids[ptr[c]:ptr[c + 1]]``,
    all within ``radii[c]`` of ``centres[c]`` — whose ball comes within ``reach_mm``
    (+1e-6) of the segment ``a``–``b``: a superset of the points within ``reach_mm``
    of it."""
    return _chunk_candidates(
        ptr,
        ids,
        centres,
        radii,
        np.ascontiguousarray(a, dtype=np.float64),
        np.ascontiguousarray(b, dtype=np.float64),
        float(reach_mm),
    )


@njit(cache=True, nogil=True)
def _first_looks(
    seen: NDArray[np.int64],
    readings: NDArray[np.float64],
    observed: NDArray[np.bool_],
    first: NDArray[np.int64],
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:  # pragma: no cover - compiled
    n = 0
    for i in range(seen.shape[0]):
        q = seen[i]
        if not observed[q] and first[q] < 0:
            first[q] = i
            n += 1
    ids = np.empty(n, dtype=np.int64)
    k = 0
    for i in range(seen.shape[0]):
        q = seen[i]
        if first[q] == i:
            ids[k] = q
            k += 1
    ids.sort()
    vals = np.empty(n)
    for k in range(n):
        vals[k] = readings[first[ids[k]]]
        first[ids[k]] = -1
    return ids, vals


def first_looks(
    seen: NDArray[np.integer],
    readings: NDArray[np.floating],
    observed: NDArray[np.bool_],
    scratch: NDArray[np.int64],
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The points of ``seen`` not yet ``observed``, sorted, each with the reading of its
    first look: ``np.unique(seen, return_index=True)`` restricted to the unobserved.
    ``scratch``: −1 over the points, left so."""
    return _first_looks(
        np.ascontiguousarray(seen, dtype=np.int64),
        np.ascontiguousarray(readings, dtype=np.float64),
        observed,
        scratch,
    )
