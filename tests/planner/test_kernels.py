"""The compiled kernels reproduce scipy's arithmetic bit for bit (values and entry order),
so the fast map update and vertex values change no result."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy import sparse

from anatomap.planner import kernels as K
from anatomap.planner.config import EpisodeConfig, MapConfig
from anatomap.planner.mapping import hilbert_map as hm
from anatomap.planner.mapping.acquisition import CellIncidence, vertex_values
from anatomap.planner.scenario.synthetic import make_synthetic
from anatomap.planner.sensing.world import build_world


def _rand(rng: np.random.Generator, n: int, m: int, density: float) -> sparse.csr_matrix:
    a = sparse.random(n, m, density=density, format="csr", random_state=rng)
    a.data = rng.standard_normal(a.nnz)
    return a


def _triple(a: sparse.csr_matrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return a.indptr, a.indices, a.data


def _same(got: tuple[np.ndarray, np.ndarray, np.ndarray], want: sparse.csr_matrix) -> None:
    np.testing.assert_array_equal(got[0], want.indptr)
    np.testing.assert_array_equal(got[1], want.indices)  # the order too
    assert np.array_equal(got[2], want.data)


@pytest.mark.parametrize("seed", range(4))
def test_matmat_is_scipys_product_in_scipys_order(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a, b = _rand(rng, 40, 60, 0.1), _rand(rng, 60, 35, 0.1)
    _same(K.csr_matmat(_triple(a), _triple(b), 35), a @ b)


@pytest.mark.parametrize("seed", range(4))
def test_plus_is_scipys_sum_canonical_or_not(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = _rand(rng, 30, 30, 0.2)
    b = _rand(rng, 30, 40, 0.1) @ _rand(rng, 40, 30, 0.1)  # unsorted rows, as a product
    c = _rand(rng, 30, 30, 0.2)
    _same(K.csr_plus_csr(_triple(a), _triple(b), 30), a + b)  # general (linked-list) path
    _same(K.csr_plus_csr(_triple(a), _triple(c), 30), a + c)  # canonical merge
    # Explicit zeros in A, skipped, give scipy's sum of A without them.
    z = a.copy()
    z.data[::3] = 0.0
    clean = z.copy()
    clean.eliminate_zeros()
    _same(K.csr_plus_csr(_triple(z), _triple(b), 30, skip_zeros=True), clean + b)
    _same(K.csr_plus_csr(_triple(z), _triple(c), 30, skip_zeros=True), clean + c)


def test_block_and_in_place_add_are_scipys() -> None:
    rng = np.random.default_rng(5)
    m = 50
    p = _rand(rng, m, m, 0.15) + sparse.identity(m, format="csr")
    block = np.sort(rng.choice(m, 12, replace=False))
    slot = np.full(m, -1, dtype=np.int64)
    slot[block] = np.arange(len(block))
    _same(K.csr_block(_triple(p), block, slot), p[block][:, block].tocsr())
    g = _rand(rng, 12, 20, 0.3) @ _rand(rng, 20, 12, 0.3)  # unsorted gain
    gc = g.tocoo()
    want = (p + sparse.csr_matrix((gc.data, (block[gc.row], block[gc.col])), shape=(m, m))).tocsr()
    _same(K.csr_add_block(_triple(p), _triple(g), block), want)
    # In place on a pattern holding every entry (explicit zeros elsewhere).
    full = sparse.csr_matrix(np.ones((m, m)))
    full.data[:] = 0.0
    dense_p = p.toarray()
    full.data[:] = dense_p.ravel()
    where = np.full(m, -1, dtype=np.int64)
    assert K.csr_scatter_add_block(_triple(full), _triple(g), block, where)
    assert np.all(where == -1)
    full.eliminate_zeros()
    _same(_triple(full), want)
    # A pattern missing an entry refuses and leaves the data alone.
    before = p.data.copy()
    assert not K.csr_scatter_add_block(_triple(p), _triple(g), block, where)
    assert np.array_equal(p.data, before)


def _pcg_reference(
    a: sparse.csr_matrix,
    b: NDArray[np.float64],
    x: NDArray[np.float64],
    m_inv: NDArray[np.float64],
    atol: float,
    maxiter: int,
) -> NDArray[np.float64]:
    """Jacobi-preconditioned conjugate gradients for SPD ``a``, from ``x``, until
    ``‖b − a x‖ ≤ atol`` (a lean loop: the local blocks are small, so scipy's
    per-iteration overhead would dominate)."""
    x = x.copy()
    r = b - a @ x
    if float(r @ r) <= atol * atol:
        return x
    z = m_inv * r
    p = z.copy()
    rz = float(r @ z)
    for _ in range(maxiter):
        ap = a @ p
        alpha = rz / float(p @ ap)
        x += alpha * p
        r -= alpha * ap
        if float(r @ r) <= atol * atol:
            break
        z = m_inv * r
        rz_new = float(r @ z)
        p *= rz_new / rz
        p += z
        rz = rz_new
    return x


def test_pcg_is_the_python_loop_bit_for_bit() -> None:
    rng = np.random.default_rng(7)
    a = _rand(rng, 80, 80, 0.05)
    spd = (a @ a.T + sparse.identity(80) * 2.0).tocsr()
    b = rng.standard_normal(80)
    x0 = rng.standard_normal(80) * 0.1
    m_inv = 1.0 / spd.diagonal()
    want = _pcg_reference(spd, b, x0, m_inv, 1e-6, 500)
    got = K.pcg_csr(_triple(spd), b, x0, m_inv, 1e-6, 500)
    assert np.array_equal(got, want)
    assert np.linalg.norm(spd @ got - b) <= 1e-6


def test_cell_incidence_max_equals_the_plain_max() -> None:
    rng = np.random.default_rng(3)
    grid = np.argwhere(rng.random((7, 6, 5)) < 0.7)
    inc = (sparse.random(30, len(grid), density=0.3, format="csr", random_state=rng) > 0).astype(
        np.float64
    )
    inc = sparse.vstack([inc, sparse.csr_matrix((1, len(grid)))]).tocsr()  # an empty cone
    inc.sort_indices()
    cells = CellIncidence.build(inc, grid)
    ei = rng.random(len(grid)) * (rng.random(len(grid)) < 0.6)
    np.testing.assert_array_equal(vertex_values(cells, ei), vertex_values(inc, ei))
    rows = np.array([30, 4, 17, 4])
    np.testing.assert_array_equal(vertex_values(cells, ei, rows), vertex_values(inc, ei, rows))
    assert vertex_values(cells, ei)[30] == 0.0


def test_world_cell_incidence_covers_every_cone_point() -> None:
    world = build_world(make_synthetic(2, seed=7), EpisodeConfig())
    cells = world.incidence_cells
    inc = world.incidence
    for v in (0, 777, 2000):
        pts = set(inc.indices[inc.indptr[v] : inc.indptr[v + 1]].tolist())
        full = cells.full_cells[cells.full_ptr[v] : cells.full_ptr[v + 1]]
        got = set(cells.rest_points[cells.rest_ptr[v] : cells.rest_ptr[v + 1]].tolist())
        for c in full:
            got |= set(cells.cell_points[cells.cell_ptr[c] : cells.cell_ptr[c + 1]].tolist())
        assert got == pts


def test_local_update_on_the_coupling_pattern_equals_the_growing_precision(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A real map's local updates on the preallocated pattern give the same bits as on
    the precision grown entry by entry (the pattern disabled)."""
    world = build_world(make_synthetic(1, seed=7), EpisodeConfig())
    rng = np.random.default_rng(0)
    batches = []
    for _ in range(6):
        centre = world.query_points_mm[rng.integers(len(world.query_points_mm))]
        d = np.linalg.norm(world.query_points_mm - centre, axis=1)
        ids = np.flatnonzero(d < 25.0)
        batches.append((ids, (rng.random(len(ids)) < 0.3).astype(float), np.full(len(ids), 25.0)))
    a = world.new_map()
    assert a.precision.nnz > 5 * a.n_hinges  # preallocated
    monkeypatch.setattr(hm, "MAX_PATTERN_ENTRIES", 0)
    hm._coupling_pattern.cache_clear()
    b = world.new_map()
    assert b.precision.nnz == b.n_hinges  # plain p0 · I
    for ids, y, w in batches:
        a.update(world.phi[ids], y, weights=w)
        b.update(world.phi[ids], y, weights=w)
        assert np.array_equal(a.mean, b.mean)
        assert np.array_equal(a._diag, b._diag)
    pa = a.precision.copy()
    pa.eliminate_zeros()
    _same(_triple(pa), b.precision)
    hm._coupling_pattern.cache_clear()


def test_global_scope_keeps_the_plain_precision() -> None:
    m = hm.HilbertMap(np.zeros(3), np.ones(3) * 40, MapConfig(hinges=(5, 5, 5), scope="global"))
    assert m.precision.nnz == m.n_hinges


def test_cone_point_hits_and_chunk_candidates_match_the_numpy_test() -> None:
    world = build_world(make_synthetic(0, seed=7), EpisodeConfig())
    tp = world.tumor_points_mm
    rng = np.random.default_rng(2)
    for _ in range(20):
        e = world.edges[rng.integers(len(world.edges))]
        u, v = int(e[0]), int(e[1])
        a, b = world.positions_mm[u], world.positions_mm[v]
        cand = world._tumor_points_near(a, b)
        assert np.all(np.diff(cand) > 0)
        t = np.array([0.5, 1.0])
        apexes = a + t[:, None] * (b - a)
        axes = (1 - t)[:, None] * world.normals[u] + t[:, None] * world.normals[v]
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        everyone = np.flatnonzero(world.tumor_reachable)
        ptr, hits = K.cone_point_hits(
            tp,
            cand,
            apexes,
            axes,
            depth_mm=world.cone.depth_mm,
            tan_half_angle=world.cone.tan_half_angle,
        )
        for k in range(2):
            want = everyone[world.cone.contains(apexes[k], axes[k], tp[everyone])]
            np.testing.assert_array_equal(hits[ptr[k] : ptr[k + 1]], want)


def test_first_looks_is_unique_of_the_unobserved() -> None:
    rng = np.random.default_rng(4)
    seen = rng.integers(0, 50, 200)
    readings = rng.random(200)
    observed = rng.random(50) < 0.4
    scratch = np.full(50, -1, dtype=np.int64)
    ids, vals = K.first_looks(seen, readings, observed, scratch)
    u, first = np.unique(seen, return_index=True)
    keep = ~observed[u]
    np.testing.assert_array_equal(ids, u[keep])
    np.testing.assert_array_equal(vals, readings[first[keep]])
    assert np.all(scratch == -1)
