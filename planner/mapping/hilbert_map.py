"""Bayesian Hilbert map (Senanayake & Ramos 2017): an online Bayesian kernel logistic map.

The occupancy probability of a point ``x`` is ``σ(wᵀφ(x))`` with RBF features
``φ_j(x) = exp(-‖x − h_j‖² / (2ℓ²))`` over hinge points ``h_j`` on a regular lattice, cut
to zero beyond ``truncate · ℓ`` (sparse features). The weights have a Gaussian
posterior ``N(μ, P⁻¹)`` learned by variational EM with the Jaakkola–Jordan bound; each
update's posterior is the next update's prior.

Two updates are implemented (``map.update``):

``coupled``
    The precision ``P`` is kept as a sparse matrix (hinges couple only through data
    points that see both); the mean solves ``P μ = P₀ μ₀ + Φᵀ(y − ½)`` by Jacobi-
    preconditioned conjugate gradients, warm-started from the previous mean.
``diagonal``
    The published fast variant: every weight is updated as if it alone explained the
    data (diagonal precision). Cheap, but overlapping hinges each absorb the same
    evidence, so the summed logit is over-counted.

Either update has a *scope* (``map.scope``):

``local`` (default)
    Each update re-optimises only the weights of the hinges the new data touch (their
    features are non-zero at a new point), plus ``map.halo`` rings of grid neighbours;
    every other weight keeps its value. This is block-coordinate variational inference:
    the touched block's mean solves ``P_AA δ = Φ_Aᵀ(w(y − ½)) − ΔP_AA μ₀_A`` exactly as
    the global system would with the rest held fixed, so the cost follows the new
    data, not the map. Weights re-enter the optimisation whenever new data touch them.
``global``
    All weights are re-solved (the mean of the whole sparse system by CG): the
    original implementation, kept for the ``paper`` preset and for comparison.

The local update tracks the information vector ``η = Pμ`` additively
(``η += Φᵀ w(y − ½)``) and stops CG at the absolute residual ``cg_rtol · ‖η‖``, the
global update's criterion (``cg_rtol · ‖P₀μ₀ + Φᵀ w(y − ½)‖``, the same vector when the
previous solve was exact).

Predictive variance of the logit, ``s² = φᵀ P⁻¹ φ``, is approximated with the diagonal
of the precision, ``s² ≈ Σ_j φ_j² / P_jj`` (exact for the diagonal update, a lower bound
per term for the coupled one). The occupancy mean uses the probit approximation
``σ(a / √(1 + π s²/8))``; its standard deviation is the part of the Bernoulli spread
due to weight uncertainty, ``√(p̄(1 − p̄)(1 − 1/√(1 + π s²/8)))``, which never exceeds 0.5.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage, sparse
from scipy.sparse.linalg import cg

from anatomap.planner.config import MapConfig
from anatomap.planner.kernels import (
    csr_add_block,
    csr_block,
    csr_matmat,
    csr_matvec,
    csr_plus_csr,
    csr_rows_dot,
    csr_scatter_add_block,
    pcg_csr,
    rbf_support,
)

__all__ = ["HilbertMap", "hinge_lattice"]


def _probit(
    a: NDArray[np.float64], s2: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Occupancy mean and bounded std from the logit's mean ``a`` and variance ``s2``."""
    kappa = 1.0 / np.sqrt(1.0 + math.pi * s2 / 8.0)
    p = 1.0 / (1.0 + np.exp(-a * kappa))
    std = np.sqrt(np.clip(p * (1.0 - p) * (1.0 - kappa), 0.0, 0.25))
    return p, std


#: The 26-neighbourhood of the hinge grid (one halo ring).
_CUBE = ndimage.generate_binary_structure(3, 3)


def hinge_lattice(
    box_min_mm: NDArray[np.floating], box_max_mm: NDArray[np.floating], shape: tuple[int, ...]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Hinge points filling the box corner to corner: ((M, 3) points, (3,) spacing mm)."""
    axes = [np.linspace(lo, hi, n) for lo, hi, n in zip(box_min_mm, box_max_mm, shape, strict=True)]
    spacing = np.array(
        [(hi - lo) / (n - 1) for lo, hi, n in zip(box_min_mm, box_max_mm, shape, strict=True)]
    )
    g = np.meshgrid(*axes, indexing="ij")
    return np.stack([a.ravel() for a in g], axis=1), spacing


def _lam(xi: NDArray[np.float64]) -> NDArray[np.float64]:
    """Jaakkola–Jordan λ(ξ) = tanh(ξ/2) / (4ξ), with λ(0) = 1/8."""
    xi = np.abs(xi)
    out = np.full_like(xi, 0.125)
    big = xi > 1e-6
    out[big] = np.tanh(xi[big] / 2.0) / (4.0 * xi[big])
    return out


#: The largest coupling pattern (entries) a local coupled map preallocates; beyond it
#: the precision grows entry by entry (the same numbers, more copying).
MAX_PATTERN_ENTRIES = 4_000_000


@functools.lru_cache(maxsize=8)
def _coupling_pattern(
    shape: tuple[int, int, int], spacing: tuple[float, float, float], cut_mm: float
) -> tuple[NDArray[np.int64], NDArray[np.int64]] | None:
    """Every hinge pair that can share a data point — within ``2 · cut`` of each other
    (with a margin), their grid offsets within twice the feature window — as a
    canonical CSR pattern ``(indptr, indices)``; None when larger than
    :data:`MAX_PATTERN_ENTRIES`."""
    sp = np.asarray(spacing)
    half = np.ceil(cut_mm / sp).astype(int)
    offs = np.stack(
        np.meshgrid(*[np.arange(-2 * h, 2 * h + 1) for h in half], indexing="ij"), -1
    ).reshape(-1, 3)
    offs = offs[np.linalg.norm(offs * sp, axis=1) <= 2.0 * cut_mm * (1 + 1e-9) + 1e-6]
    m = int(np.prod(shape))
    if m * len(offs) > MAX_PATTERN_ENTRIES:
        return None
    grid = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    nb = grid[:, None, :] + offs[None, :, :]
    ok = np.all((nb >= 0) & (nb < np.asarray(shape)), axis=2)
    raveled = np.ravel_multi_index(np.moveaxis(np.where(ok[..., None], nb, 0), 2, 0), shape)
    flat: NDArray[np.int64] = np.where(ok, raveled, m)  # out of the grid: sorts last, dropped
    flat.sort(axis=1)
    counts = ok.sum(axis=1)
    indptr = np.zeros(m + 1, dtype=np.int64)
    indptr[1:] = np.cumsum(counts)
    indices = flat[flat < m].astype(np.int64)
    indptr.flags.writeable = False
    indices.flags.writeable = False
    return indptr, indices


def _initial_precision(hmap: HilbertMap, p0: float) -> tuple[sparse.csr_matrix, bool]:
    """The prior precision ``p0 · I``, and whether it is preallocated: a local coupled
    map stores it on the coupling pattern (explicit zeros off the diagonal), so each
    update adds its block in place instead of re-assembling the matrix."""
    m = hmap.n_hinges
    c = hmap.config
    if c.scope == "local" and c.update == "coupled":
        cut = c.truncate * hmap.length_scale_mm
        pattern = _coupling_pattern(
            hmap.shape,
            (float(hmap.spacing_mm[0]), float(hmap.spacing_mm[1]), float(hmap.spacing_mm[2])),
            float(cut),
        )
        if pattern is not None:
            indptr, indices = pattern
            rows = np.repeat(np.arange(m), np.diff(indptr))
            data = np.where(indices == rows, p0, 0.0)
            out = sparse.csr_matrix((data, indices, indptr), shape=(m, m), copy=False)
            out.has_canonical_format = True
            return out, True
    return sparse.identity(m, format="csr") * p0, False


class HilbertMap:
    """Online Bayesian Hilbert map over an axis-aligned box.

    Parameters
    ----------
    box_min_mm, box_max_mm : (3,) float
        The anatomy box (world frame, mm) the hinge lattice fills.
    config : MapConfig
        Hinge lattice shape, kernel width, truncation, prior, update rule.
    """

    def __init__(
        self,
        box_min_mm: NDArray[np.floating],
        box_max_mm: NDArray[np.floating],
        config: MapConfig | None = None,
    ) -> None:
        self.config = config or MapConfig()
        self.box_min_mm = np.asarray(box_min_mm, dtype=np.float64)
        self.box_max_mm = np.asarray(box_max_mm, dtype=np.float64)
        #: The hinge lattice's shape (:meth:`MapConfig.lattice_shape` of the box).
        ext = self.box_max_mm - self.box_min_mm
        self.shape = self.config.lattice_shape((float(ext[0]), float(ext[1]), float(ext[2])))
        self.hinges_mm, self.spacing_mm = hinge_lattice(
            self.box_min_mm, self.box_max_mm, self.shape
        )
        self.length_scale_mm = float(self.config.length_scale_factor * self.spacing_mm.mean())
        self.n_hinges = len(self.hinges_mm)
        m = self.n_hinges
        self.mean = np.full(m, float(self.config.prior_mean))
        p0 = 1.0 / self.config.prior_variance
        self.precision, in_place = _initial_precision(self, p0)
        #: Scratch of the in-place update; None when the precision is not on the
        #: coupling pattern (then each update re-assembles it).
        self._where = np.full(m, -1, dtype=np.int64) if in_place else None
        self._diag = np.full(m, p0)
        self._eta = p0 * self.mean  # the information vector P₀μ₀
        self._slot = np.full(m, -1, dtype=np.int64)  # hinge -> position in a local block
        self.n_updates = 0
        self.n_points_seen = 0
        #: Hinges whose weights changed in the last update (None: possibly all).
        self.last_block: NDArray[np.int64] | None = None

    # ------------------------------------------------------------------ features
    def features(self, points_mm: NDArray[np.floating]) -> sparse.csr_matrix:
        """Sparse RBF features, (P, M) csr float64 (kernel cut beyond truncate · ℓ).

        The support (hinges within the cut of each point) comes from a compiled loop
        (:func:`~anatomap.planner.kernels.rbf_support`); the kernel values from numpy.
        """
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        ell = self.length_scale_mm
        cut = self.config.truncate * ell
        half = np.ceil(cut / self.spacing_mm).astype(int)
        offsets = np.stack(
            np.meshgrid(*[np.arange(-h, h + 1) for h in half], indexing="ij"), -1
        ).reshape(-1, 3)
        base = np.rint((pts - self.box_min_mm) / self.spacing_mm).astype(np.int64)
        rows, cols, d2 = rbf_support(
            pts, base, offsets, self.box_min_mm, self.spacing_mm, self.shape, cut
        )
        vals = np.exp(-d2 / (2.0 * ell * ell))
        return sparse.csr_matrix((vals, (rows, cols)), shape=(len(pts), self.n_hinges))

    # ------------------------------------------------------------------ update
    def update(
        self,
        phi: sparse.csr_matrix,
        labels: NDArray[np.bool_] | NDArray[np.floating],
        weights: NDArray[np.floating] | None = None,
    ) -> None:
        """Absorb observations: feature rows ``phi`` (n, M), ``labels`` (n,) binary or
        soft (tumor probabilities in [0, 1]: the Bernoulli log-likelihood y·a − log(1 +
        eᵃ) and its Jaakkola–Jordan bound are linear in y).

        ``weights`` (n,) counts repeated observations: weight k is exactly k copies
        (and may be fractional: evidence per mm of travel, a prior's confidence).
        """
        if phi.shape[0] == 0:
            self.last_block = np.zeros(0, dtype=np.int64)
            return
        y = np.asarray(labels, dtype=np.float64)
        wts = np.ones(len(y)) if weights is None else np.asarray(weights, dtype=np.float64)
        if self.config.scope == "local":
            self._update_local(phi.tocsr(), y, wts)
        else:
            self._update_global(phi, y, wts)
            self.last_block = None
        self.n_updates += 1
        self.n_points_seen += int(wts.sum())

    def _update_global(
        self, phi: sparse.csr_matrix, y: NDArray[np.float64], wts: NDArray[np.float64]
    ) -> None:
        rhs_data = phi.T @ (wts * (y - 0.5))
        p0 = self.precision
        b0 = p0 @ self.mean
        d0 = self._diag
        mean = self.mean
        phi_sq = phi.multiply(phi).tocsr()
        for _ in range(self.config.em_iterations):
            # E-step: ξ² = E[(wᵀφ)²] under the current posterior estimate.
            a = phi @ mean
            s2 = phi_sq @ (1.0 / self._diag)
            lam = wts * _lam(np.sqrt(s2 + a * a))
            if self.config.update == "diagonal":
                diag = d0 + 2.0 * (phi_sq.T @ lam)
                mean = (d0 * self.mean + rhs_data) / diag
                self._diag = diag
                self.precision = sparse.diags(diag, format="csr")
            else:
                prec = (p0 + 2.0 * (phi.T @ sparse.diags(lam) @ phi)).tocsr()
                diag = prec.diagonal()
                m_inv = sparse.diags(1.0 / diag)
                mean, _ = cg(
                    prec, b0 + rhs_data, x0=mean, rtol=self.config.cg_rtol, maxiter=500, M=m_inv
                )
                self._diag = diag
                self.precision = prec
        self.mean = np.asarray(mean, dtype=np.float64)
        self._eta += np.asarray(rhs_data).ravel()

    def touched_block(self, phi: sparse.csr_matrix) -> NDArray[np.int64]:
        """Hinges a local update of ``phi`` re-optimises: those with a non-zero feature
        at some new point, grown by ``map.halo`` rings of grid neighbours (sorted)."""
        touched = np.zeros(self.n_hinges, dtype=bool)
        touched[phi.indices] = True
        if self.config.halo > 0:
            grid = touched.reshape(self.shape)
            grid = ndimage.binary_dilation(grid, _CUBE, iterations=self.config.halo)
            touched = grid.ravel()
        return np.flatnonzero(touched)

    def _update_local(
        self, phi: sparse.csr_matrix, y: NDArray[np.float64], wts: NDArray[np.float64]
    ) -> None:
        """The block update. Its sparse products and sums run in compiled kernels that
        reproduce scipy's arithmetic and entry order exactly (:func:`csr_matmat`,
        :func:`csr_plus_csr`, :func:`csr_block`, :func:`csr_add_block`): the same bits
        as the scipy formulation ``Φ_Bᵀ diag(λ) Φ_B``, ``P[B][:, B] + G`` and
        ``P + embed(G)``, without its per-call overhead or the global re-assembly."""
        block = self.touched_block(phi)
        self.last_block = block
        k = len(block)
        slot = self._slot
        slot[block] = np.arange(k)
        # The new rows in block coordinates (their columns all lie in the block).
        n = phi.shape[0]
        phi_b = sparse.csr_matrix((phi.data, slot[phi.indices], phi.indptr), shape=(n, k))
        prec = self.precision
        prior_block = csr_block((prec.indptr, prec.indices, prec.data), block, slot)
        slot[block] = -1
        phi_bt = phi_b.T.tocsr()
        phi_bt_t = (phi_bt.indptr, phi_bt.indices, phi_bt.data)
        phi_b_sq = sparse.csr_matrix((phi_b.data**2, phi_b.indices, phi_b.indptr), shape=(n, k))
        per_row = np.diff(phi_b.indptr)
        mu0 = self.mean[block]
        rhs = np.asarray(phi_bt @ (wts * (y - 0.5))).ravel()
        self._eta[block] += rhs
        atol = self.config.cg_rtol * float(np.linalg.norm(self._eta))
        diag = self._diag[block]
        delta = np.zeros(k)
        gain: tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]] | None = None
        for _ in range(self.config.em_iterations):
            mu = mu0 + delta
            a = phi_b @ mu
            s2 = phi_b_sq @ (1.0 / diag)
            lam2 = 2.0 * wts * _lam(np.sqrt(s2 + a * a))
            if self.config.update == "diagonal":
                diag = self._diag[block] + phi_b_sq.T @ lam2
                delta = (rhs - (diag - self._diag[block]) * mu0) / diag
                continue
            scaled = phi_b.data * np.repeat(lam2, per_row)
            gain = csr_matmat(phi_bt_t, (phi_b.indptr, phi_b.indices, scaled), k)
            sp, sj, sx = csr_plus_csr(prior_block, gain, k, skip_zeros=True)
            diag = sparse.csr_matrix((sx, sj, sp), shape=(k, k)).diagonal()
            b = rhs - csr_matvec(gain, mu0)
            delta = pcg_csr((sp, sj, sx), b, delta, 1.0 / diag, atol, 500)
        self.mean[block] = mu0 + delta
        self._diag[block] = diag
        if self.config.update == "diagonal":
            self.precision = sparse.diags(self._diag, format="csr")
            return
        assert gain is not None
        triple = (prec.indptr, prec.indices, prec.data)
        if self._where is not None and csr_scatter_add_block(triple, gain, block, self._where):
            return  # added in place: the coupling pattern held every entry
        self._where = None  # re-assembled below: the explicit zeros are dropped
        pp, pj, px = csr_add_block((prec.indptr, prec.indices, prec.data), gain, block)
        m = self.n_hinges
        self.precision = sparse.csr_matrix((px, pj, pp), shape=(m, m))
        self.precision.has_canonical_format = True

    # ------------------------------------------------------------------ predict
    def logit_moments(
        self, phi: sparse.csr_matrix, phi_sq: sparse.csr_matrix | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Mean and variance of the logit ``wᵀφ`` at feature rows ``phi``."""
        if phi_sq is None:
            phi_sq = phi.multiply(phi).tocsr()
        return np.asarray(phi @ self.mean), np.asarray(phi_sq @ (1.0 / self._diag))

    def predict(
        self, phi: sparse.csr_matrix, phi_sq: sparse.csr_matrix | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Occupancy mean (probit approximation) and bounded standard deviation (≤ 0.5)."""
        a, s2 = self.logit_moments(phi, phi_sq)
        return _probit(a, s2)

    def predict_rows(
        self, phi: sparse.csr_matrix, phi_sq: sparse.csr_matrix, rows: NDArray[np.int64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """:meth:`predict` of ``phi[rows]`` without slicing (the same numbers)."""
        a = csr_rows_dot(phi.indptr, phi.indices, phi.data, rows, self.mean)
        s2 = csr_rows_dot(phi_sq.indptr, phi_sq.indices, phi_sq.data, rows, 1.0 / self._diag)
        return _probit(a, s2)

    def predict_points(
        self, points_mm: NDArray[np.floating]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return self.predict(self.features(points_mm))
