import numpy as np
import pytest

from anatomap.planner.config import MapConfig
from anatomap.planner.geometry.points import lattice_points
from anatomap.planner.mapping.hilbert_map import HilbertMap
from anatomap.planner.metrics import auprc


def _sphere_scan(update: str):
    box_min, box_max = np.zeros(3), np.array([80.0, 80.0, 50.0])
    centre, radius = np.array([40.0, 38.0, 25.0]), 11.0
    m = HilbertMap(box_min, box_max, MapConfig(update=update))
    data = lattice_points(box_min, box_max, 3.0)
    rng = np.random.default_rng(0)
    rng.shuffle(data)
    labels = np.linalg.norm(data - centre, axis=1) <= radius
    for chunk in np.array_split(np.arange(len(data)), 8):
        m.update(m.features(data[chunk]), labels[chunk])
    evalp = lattice_points(box_min, box_max, 2.5) + 0.3
    truth = np.linalg.norm(evalp - centre, axis=1) <= radius
    p, std = m.predict_points(evalp)
    return auprc(truth, p), p, std, truth


def test_coupled_map_learns_a_sphere():
    score, p, _std, truth = _sphere_scan("coupled")
    assert score >= 0.9
    assert p[truth].mean() > 0.5 > p[~truth].mean()


def test_std_is_bounded_and_shrinks_with_data():
    m = HilbertMap(np.zeros(3), np.full(3, 60.0), MapConfig(hinges=(8, 8, 8)))
    x = lattice_points(np.zeros(3), np.full(3, 60.0), 5.0)
    p0, s0 = m.predict_points(x)
    assert np.allclose(p0, 0.5)
    assert np.all(s0 <= 0.5) and s0.max() > 0.3
    m.update(m.features(x), np.zeros(len(x), bool))
    p1, s1 = m.predict_points(x)
    assert np.all(s1 <= s0 + 1e-12)
    assert p1.max() < 0.2


def test_diagonal_update_over_counts_and_misses_tumors():
    # The published fast update treats each weight alone; DESIGN.md warns it can miss
    # small tumors. It must still run and be worse than the coupled update here.
    diag, *_ = _sphere_scan("diagonal")
    coupled, *_ = _sphere_scan("coupled")
    assert coupled > diag


def test_features_are_truncated_and_sparse():
    m = HilbertMap(np.zeros(3), np.full(3, 100.0), MapConfig())
    phi = m.features(np.array([[50.0, 50.0, 50.0]]))
    d = np.linalg.norm(m.hinges_mm[phi.indices] - 50.0, axis=1)
    assert phi.nnz < m.n_hinges / 10
    assert d.max() <= m.config.truncate * m.length_scale_mm + 1e-9
    assert phi.data == pytest.approx(np.exp(-(d**2) / (2 * m.length_scale_mm**2)))


@pytest.mark.parametrize("scope", ["local", "global"])
def test_prior_mean_sets_unexplored_tissue_and_enters_the_posterior(scope):
    # map.prior_mean m: every weight starts at m, so far from data the logit is
    # m · Σφ with variance prior_variance · Σφ², read through the probit.
    cfg = MapConfig(hinges=(8, 8, 8), prior_mean=-0.5, scope=scope, em_iterations=6, cg_rtol=1e-10)
    m = HilbertMap(np.zeros(3), np.full(3, 70.0), cfg)
    far = np.array([[60.0, 60.0, 60.0], [55.0, 62.0, 58.0]])
    phi_far = m.features(far)
    s1 = np.asarray(phi_far.sum(axis=1)).ravel()
    s2 = np.asarray(phi_far.multiply(phi_far).sum(axis=1)).ravel()
    kappa = 1.0 / np.sqrt(1.0 + np.pi * cfg.prior_variance * s2 / 8.0)
    expect = 1.0 / (1.0 + np.exp(0.5 * s1 * kappa))
    p0, _ = m.predict(phi_far)
    assert p0 == pytest.approx(expect)
    assert np.all(p0 < 0.5)
    # Data in one corner: the posterior mean solves P μ = P₀ μ₀ + Φᵀ(y − ½) and the
    # tracked information vector is that right-hand side.
    x = lattice_points(np.zeros(3), np.full(3, 25.0), 4.0)
    y = np.linalg.norm(x - 12.0, axis=1) < 6.0
    phi = m.features(x)
    m.update(phi, y)
    rhs = -0.5 / cfg.prior_variance + np.asarray(phi.T @ (y - 0.5)).ravel()
    assert m._eta == pytest.approx(rhs)
    resid = m.precision @ m.mean - rhs
    assert np.abs(resid).max() < 1e-6 * np.abs(rhs).max()
    # Weights no data touched keep the prior mean; far tissue keeps its prior value.
    untouched = np.setdiff1d(np.arange(m.n_hinges), phi.indices)
    assert np.all(m.mean[untouched] == -0.5)
    assert m.predict(phi_far)[0] == pytest.approx(p0)
