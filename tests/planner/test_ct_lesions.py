"""Issue 11: the CT's lesion register (lesions as objects the probe rules out or finds)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from anatomap.planner.episode.loop import open_episode, run_episode
from anatomap.planner.mapping.ct_lesions import SEARCH_SIGMAS, LesionRegister
from anatomap.planner.planning.lesion import GainLesion
from anatomap.planner.sensing.prior import ct_prior
from anatomap.planner.sensing.world import build_world
from anatomap.planner.testing import tiny_config, tiny_scenario


def _line_lattice(n: int = 21, spacing: float = 2.0) -> np.ndarray:
    """Query points on a straight line, 2 mm apart, centred on the origin."""
    x = (np.arange(n) - n // 2) * spacing
    return np.stack([x, np.zeros(n), np.zeros(n)], axis=1)


def test_register_candidates_weights_and_probability_by_hand() -> None:
    pts = _line_lattice()
    # One lesion at the origin, radius 1 mm (covers only its own point), σ = 2 mm:
    # candidates within 2.5 σ + spacing = 7 mm, i.e. x ∈ {−6, …, 6}: 7 points.
    reg = LesionRegister.from_lesions(pts, 2.0, np.zeros((1, 3)), np.array([1.0]), 2.0, 1.0)
    assert reg.n_lesions == 1 and len(reg.live) == 7
    x = pts[reg.candidates, 0]
    np.testing.assert_array_equal(x, pts[reg.covers.indices, 0])  # each covers itself only
    w = np.exp(-(x**2) / 8.0)
    np.testing.assert_allclose(reg.weights, w / w.sum())
    q = reg.probability()
    # Existence 1: the lesion is somewhere among its candidates, so q sums to 1.
    assert q.sum() == pytest.approx(1.0)
    assert q[10] == pytest.approx(1.0 / w.sum())  # the centre, weight exp(0) = 1
    assert q[0] == 0.0 and q[20] == 0.0  # beyond the search radius
    # Reference radius 2 mm: the lesion counts (2/1)³ = 8 times its probability.
    np.testing.assert_allclose(reg.probability(2.0), 8.0 * q)


def test_healthy_looks_rule_candidates_out_and_bayes_renormalises() -> None:
    pts = _line_lattice()
    e = 0.8
    reg = LesionRegister.from_lesions(pts, 2.0, np.zeros((1, 3)), np.array([1.0]), 2.0, e)
    w = reg.weights.copy()
    observed = np.zeros(len(pts), dtype=bool)
    observed[[10, 11]] = True  # x = 0 and 2 read healthy
    reg.update(observed, np.zeros(len(pts), dtype=bool))
    alive = reg.live
    assert alive.sum() == 5 and not reg.found.any()
    w_live = w[alive].sum()
    q = reg.probability()
    # P(at candidate c | not at the ruled-out ones) = e w_c / (e W_live + 1 − e).
    assert q[10] == 0.0 and q[11] == 0.0
    w_at = w[np.flatnonzero(pts[reg.candidates, 0] == -2.0)[0]]
    assert q[9] == pytest.approx(e * w_at / (e * w_live + 1.0 - e))
    assert q.sum() == pytest.approx(e * w_live / (e * w_live + 1.0 - e))
    # Everything read healthy: the lesion is not there; nothing is left to look for.
    reg.update(np.ones(len(pts), dtype=bool), np.zeros(len(pts), dtype=bool))
    assert not reg.live.any() and not reg.probability().any()


def test_a_tumor_reading_finds_the_lesion_and_it_leaves_the_register() -> None:
    pts = _line_lattice()
    centres = np.array([[-10.0, 0, 0], [10.0, 0, 0]])
    reg = LesionRegister.from_lesions(pts, 2.0, centres, np.array([1.0, 1.0]), 2.0, 1.0)
    positive = np.zeros(len(pts), dtype=bool)
    positive[16] = True  # x = 12: beside the second lesion's CT position
    reg.update(positive.copy(), positive)
    assert reg.found.tolist() == [False, True]
    q = reg.probability()
    assert q[pts[:, 0] > 2].sum() == 0.0  # the found lesion adds nothing any more
    assert q.sum() == pytest.approx(1.0)  # the first is still looked for


def test_ct_lesion_list_sits_on_the_true_lesions_at_sigma_zero() -> None:
    cfg = tiny_config(prior={"source": "ct", "registration_sigma_mm": 0.0, "false_lesions": 1})
    world = build_world(tiny_scenario(), cfg)
    prior = ct_prior(world, cfg.prior, np.random.default_rng(0))
    n = len(world.lesion_slices)
    true = np.array([world.tumor_points_mm[s].mean(axis=0) for s in world.lesion_slices])
    np.testing.assert_allclose(prior.lesion_centres_mm[:n], true)
    np.testing.assert_allclose(prior.lesion_radii_mm[:n], 0.5 * np.array(world.lesion_diameters_mm))
    np.testing.assert_allclose(prior.lesion_centres_mm[n:], prior.false_centres_mm)
    # With σ the list moves by the displacement at the lesion (never by more than 3 σ
    # plus a lattice spacing at these sizes), and dropped lesions leave it.
    cfg5 = tiny_config(prior={"source": "ct", "registration_sigma_mm": 5.0})
    p5 = ct_prior(world, cfg5.prior, np.random.default_rng(0))
    shift = np.linalg.norm(p5.lesion_centres_mm - true[p5.shown], axis=1)
    assert np.all(shift > 0) and np.all(shift < 3 * 5.0 + cfg5.map.lattice_mm)


def test_episode_register_reaches_gain_lesion_unless_switched_off() -> None:
    scn = tiny_scenario()
    off = tiny_config(prior={"source": "ct", "lesion_register": False})
    on = tiny_config(prior={"source": "ct"})  # on by default with a CT prior
    world = build_world(scn, on)
    e_off = open_episode(world, "gain-lesion", off, 0, seed=2)
    e_on = open_episode(world, "gain-lesion", on, 0, seed=2)
    assert e_off.context().ct_lesion_value is None
    ctx = e_on.context()
    q = ctx.ct_lesion_value
    assert q is not None and e_on.lesion_register is not None
    assert e_on.lesion_register.n_lesions == int(e_on.prior.shown.sum())
    # gain-lesion values every unsensed point at least at the register's value.
    w = GainLesion(on).weights(ctx)
    vq = on.map.lattice_mm**3
    unsensed = ~ctx.observed
    assert np.all(w[unsensed] >= q[unsensed] * vq - 1e-12)
    # Candidates lie within 2.5 σ + one spacing of their CT lesion.
    reg = e_on.lesion_register
    sigma, sp = on.prior.registration_sigma_mm, on.map.lattice_mm
    d = np.linalg.norm(
        world.query_points_mm[reg.candidates] - reg.centroids_mm[reg.lesion_of], axis=1
    )
    assert d.max() <= SEARCH_SIGMAS * sigma + sp + 1e-9
    assert reg.covers.shape == (len(reg.live), len(world.query_points_mm))
    # The oracle never sees it.
    a = run_episode(scn, "oracle", config=off, seed=2)
    b = run_episode(scn, "oracle", config=on, seed=2)
    assert a.path == b.path and math.isclose(a.arc_length_mm, b.arc_length_mm)
