"""Issue 11: the observation model, the noisy sensor, the CT prior and per-lesion metrics."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from anatomap.planner.config import EpisodeConfig, preset
from anatomap.planner.episode.loop import open_episode, run_episode
from anatomap.planner.errors import ConfigError
from anatomap.planner.evaluation.lesions import lesion_summary, wilson_interval
from anatomap.planner.mapping.acquisition import expected_improvement, vertex_values
from anatomap.planner.scenario import LABEL_TUMOR, Tumor
from anatomap.planner.sensing.prior import ct_prior, displacement_field, soft_labels
from anatomap.planner.sensing.world import SensingResult, build_world, reading_likelihood
from anatomap.planner.testing import tiny_config, tiny_scenario

NOISE = {"miss_rate_surface": 0.05, "miss_rate_deep": 0.3, "false_positive_rate": 0.02}


# ---------------------------------------------------------------- likelihood
def test_reading_likelihood_hand_worked() -> None:
    # d = 0.8, f = 0.1: reads tumor 0.8 / (0.8 + 0.1); reads healthy 0.2 / (0.2 + 0.9).
    pos, neg = reading_likelihood(np.array([0.8, 1.0]), 0.1)
    assert pos[0] == pytest.approx(8 / 9)
    assert neg[0] == pytest.approx(2 / 11)
    # A perfect detector: a healthy reading is certain; a tumor reading is 1 / 1.1.
    assert neg[1] == 0.0 and pos[1] == pytest.approx(1 / 1.1)
    # Noiseless: the readings are the labels.
    pos0, neg0 = reading_likelihood(np.array([1.0]), 0.0)
    assert pos0[0] == 1.0 and neg0[0] == 0.0


def test_detection_probability_over_depth_and_rim() -> None:
    cfg = tiny_config(sensor={**NOISE, "lateral_falloff": 0.5})
    world = build_world(tiny_scenario(), cfg)
    d = world.detection_probability(np.array([0.0, 0.5, 1.0, 1.0]), np.array([0, 0, 0, 1.0]))
    # miss 0.05 → 0.30 linearly: 0.95, 1 − 0.175, 0.70; at the rim × (1 − 0.5).
    np.testing.assert_allclose(d, [0.95, 0.825, 0.70, 0.35])


def test_posterior_labels_combine_odds() -> None:
    """The map learns q = p r / (p r + (1 − p)(1 − r)): at p = ½ the reading itself, and
    two healthy readings at p = 0.2 and r = 0.25 give 0.2·0.25 / (0.05 + 0.6)."""
    cfg = tiny_config(sensor=NOISE)
    world = build_world(tiny_scenario(), cfg)
    ep = open_episode(world, "astar-distance", cfg, 0, seed=1)
    ids = np.array([5, 6])
    p, _ = ep.map.predict_rows(world.phi, world.phi_sq, ids)
    r = np.array([0.25, 0.97])
    q = ep.posterior_labels(ids, r)
    np.testing.assert_allclose(q, p * r / (p * r + (1 - p) * (1 - r)))
    np.testing.assert_array_equal(ep.posterior_labels(ids, np.array([0.0, 1.0])), [0.0, 1.0])
    assert pytest.approx(0.05 / 0.65) == 0.2 * 0.25 / (0.2 * 0.25 + 0.8 * 0.75)


def test_cell_labels_read_a_lesion_between_lattice_points() -> None:
    """A 2 mm lesion centred on a corner of the 4 mm lattice holds no lattice point: the
    centre sensor reads none of it; with ``cell_labels = any`` exactly the 8 points whose
    cells meet at that corner read tumor, and the scenario's own tumors stay tumor."""
    scn = tiny_scenario()
    centre = build_world(scn, tiny_config())
    lat = centre.lattice
    # A lattice point whose 7 neighbours towards +x, +y, +z are query points too.
    grid = lat.ids
    corner = next(
        (i, j, k)
        for i, j, k in np.argwhere(grid[:-1, :-1, :-1] >= 0)
        if (grid[i : i + 2, j : j + 2, k : k + 2] >= 0).all()
    )
    block = grid[corner[0] : corner[0] + 2, corner[1] : corner[1] + 2, corner[2] : corner[2] + 2]
    at = lat.origin_mm + (np.array(corner) + 0.5) * lat.spacing_mm
    offsets = np.array(list(itertools.product((-0.8, 0.8), repeat=3)))
    lesion = Tumor(points_mm=at + offsets, volume_mm3=4.0)
    small = dataclasses.replace(scn, id="tiny-corner", tumors=(*scn.tumors, lesion))
    w_centre = build_world(small, tiny_config())
    w_any = build_world(small, tiny_config(sensor={"cell_labels": "any"}))
    assert not w_centre.query_labels[block.ravel()].any()
    assert w_any.query_labels[block.ravel()].all()
    extra = np.flatnonzero(w_any.query_labels & ~w_centre.query_labels)
    assert set(block.ravel()) <= set(extra.tolist())
    # Every other new tumor reading has a point of the scenario's tumors in its cell.
    for q in set(extra.tolist()) - set(block.ravel()):
        d = np.abs(scn.tumor_points_mm - w_any.query_points_mm[q]).max(axis=1)
        assert d.min() <= lat.spacing_mm / 2 + 1e-9
    assert (w_any.query_labels >= w_centre.query_labels).all()
    np.testing.assert_array_equal(lat.cell_ids(at + offsets), np.sort(block.ravel()))


# ---------------------------------------------------------------- noisy readings
def _edge_readings(seed: int, cfg: EpisodeConfig) -> list[np.ndarray]:
    world = build_world(tiny_scenario(), cfg)
    ep = open_episode(world, "astar-distance", cfg, 0, seed=seed)
    out = []
    u, v = (int(x) for x in world.edges[0])
    for _ in range(3):  # the same edge three times: cached geometry, fresh draws
        res, _ = world.sense_edge(u, v, 2, ep.detected)
        assert res.readings is None and res.depth_fraction is not None
        ep.absorb(res, np.array([1.0, 2.0]))
        out.append(ep.last_readings.copy())
    return out


def test_noisy_readings_are_seeded_per_trial_and_drawn_per_look() -> None:
    cfg = tiny_config(sensor={**NOISE, "false_positive_rate": 0.3})
    a, b, c = _edge_readings(7, cfg), _edge_readings(7, cfg), _edge_readings(8, cfg)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)  # same seed: same readings
    assert any(not np.array_equal(x, y) for x, y in zip(a, c, strict=True))
    # The edge cache never caches draws: the three passes read differently.
    assert not np.array_equal(a[0], a[1]) or not np.array_equal(a[1], a[2])
    # Every soft label is one of the two likelihood values of its look.
    assert np.all((a[0] > 0) & (a[0] < 1))


def test_noiseless_readings_are_the_truth_and_draw_nothing() -> None:
    cfg = tiny_config()
    world = build_world(tiny_scenario(), cfg)
    ep = open_episode(world, "astar-distance", cfg, 0, seed=1)
    state = ep.sensor_rng.bit_generator.state
    u, v = (int(x) for x in world.edges[0])
    res, _ = world.sense_edge(u, v, 2, ep.detected)
    ep.absorb(res, np.array([1.0, 2.0]))
    np.testing.assert_array_equal(ep.last_readings, world.query_labels[res.observed])
    assert ep.sensor_rng.bit_generator.state == state


def test_reported_readings_are_checked() -> None:
    cfg = tiny_config()
    world = build_world(tiny_scenario(), cfg)
    ep = open_episode(world, "astar-distance", cfg, 0, seed=1)
    ids = np.array([1, 2, 3])
    with pytest.raises(ValueError, match="readings: 2 values for 3 looks"):
        ep.absorb(SensingResult(ids, [np.zeros(0, np.int64)], readings=np.zeros(2)), [1.0])
    with pytest.raises(ValueError, match=r"must lie in \[0, 1\]"):
        ep.absorb(SensingResult(ids, [np.zeros(0, np.int64)], readings=np.full(3, 2.0)), [1.0])
    # A robot's report (tumor probabilities) is taken as the looks' readings.
    ep.absorb(SensingResult(ids, [np.zeros(0, np.int64)], readings=np.full(3, 0.9)), [1.0])
    np.testing.assert_array_equal(ep.last_readings, [0.9, 0.9, 0.9])


# ---------------------------------------------------------------- evidence model
def _pass_weights(step: float, evidence: str) -> dict[int, float]:
    """Total map weight each lattice point gets from one straight pass of edges."""
    cfg = tiny_config(planner={"step_mm": step}, map={"evidence": evidence})
    world = build_world(tiny_scenario(), cfg)
    ep = open_episode(world, "astar-distance", cfg, 0, seed=1)
    ep.pending.clear()
    ep.observed[:] = False
    path = [0, 1, 2, 3, 4, 5, 6, 7]
    for u, v in itertools.pairwise(path):
        seg = float(np.linalg.norm(world.positions_mm[v] - world.positions_mm[u]))
        n = max(1, int(np.ceil(seg / step - 1e-9)))
        res, _ = world.sense_edge(u, v, n, ep.detected)
        ep.absorb(res, ep.length_mm + np.arange(1, n + 1) / n * seg)
        ep.length_mm += seg
    total: dict[int, float] = {}
    for ids, _, w in ep.pending:
        for i, x in zip(ids.tolist(), w.tolist(), strict=True):
            total[i] = total.get(i, 0.0) + x
    return total


def test_per_point_evidence_is_fixed_whatever_the_step_or_resights() -> None:
    w_fine, w_coarse = _pass_weights(1.0, "per-point"), _pass_weights(4.0, "per-point")
    weight = EpisodeConfig().map.evidence_weight
    assert set(w_fine.values()) == {weight} == set(w_coarse.values())
    # The points seen at both steps (almost all) carry the same evidence.
    common = set(w_fine) & set(w_coarse)
    assert len(common) >= 0.9 * max(len(w_fine), len(w_coarse))


def test_per_mm_evidence_is_step_independent_and_per_look_is_not() -> None:
    sums = {s: sum(_pass_weights(s, "per-mm").values()) for s in (1.0, 2.0, 4.0)}
    assert sums[1.0] == pytest.approx(sums[2.0], rel=0.1)
    assert sums[4.0] == pytest.approx(sums[2.0], rel=0.1)
    looks = {s: sum(_pass_weights(s, "per-look").values()) for s in (1.0, 4.0)}
    assert looks[1.0] > 2 * looks[4.0]  # the paper's model: evidence ∝ 1 / step


def test_per_point_ei_vanishes_on_sensed_tissue() -> None:
    scn = tiny_scenario()
    cfg = tiny_config(stop={"max_iterations": 6})
    world = build_world(scn, cfg)
    ep = open_episode(world, "ours", cfg, 0, seed=2)
    for _ in range(4):
        if ep.done:
            break
        ep.step()
        ep.update_map()  # the map's view of everything sensed so far
        ep.evaluate_ei()
        assert ep.observed.any()
        assert np.all(ep.ei[ep.observed] == 0.0)
        assert ep.g.max() > 0.0  # unsensed tissue still has value
        # Incremental and exact: as computed from scratch with the known points masked.
        p, std = ep.map.predict(world.phi, world.phi_sq)
        ei = expected_improvement(p, std, float(p.max()), cfg.planner.xi)
        ei[ep.observed] = 0.0
        np.testing.assert_array_equal(ep.ei, ei)
        np.testing.assert_array_equal(ep.g, vertex_values(world.incidence, ei))


def test_paper_preset_keeps_the_per_look_model() -> None:
    assert preset("paper").map.evidence == "per-look"
    assert EpisodeConfig().map.evidence == "per-point"
    with pytest.raises(ConfigError, match=r"map\.evidence"):
        EpisodeConfig.from_dict({"map": {"evidence": "per-day"}})
    with pytest.raises(ConfigError, match=r"sensor\.miss_rate_deep"):
        EpisodeConfig.from_dict({"sensor": {"miss_rate_deep": 1.0}})
    with pytest.raises(ConfigError, match=r"prior\.source"):
        EpisodeConfig.from_dict({"prior": {"source": "mri"}})


# ---------------------------------------------------------------- CT prior
def test_displacement_field_rms_within_ten_percent_of_sigma() -> None:
    world = build_world(tiny_scenario(), tiny_config())
    pts = world.query_points_mm
    for sigma in (2.0, 5.0, 20.0):
        for seed in range(3):
            u = displacement_field(pts, sigma, 0.5, 40.0, np.random.default_rng(seed))
            rms = float(np.sqrt(np.mean(np.sum(u**2, axis=1))))
            assert rms == pytest.approx(sigma, rel=0.1)
            # Smooth: neighbouring lattice points move alike.
            near = np.linalg.norm(pts[1:] - pts[:-1], axis=1) < 4.5
            jump = np.linalg.norm(u[1:] - u[:-1], axis=1)[near]
            assert float(np.median(jump)) < 0.25 * sigma
    assert not displacement_field(pts, 0.0, 0.5, 40.0, np.random.default_rng(0)).any()


def test_sigma_zero_puts_the_prior_on_the_true_tumors() -> None:
    cfg = tiny_config(prior={"source": "ct", "registration_sigma_mm": 0.0})
    world = build_world(tiny_scenario(), cfg)
    prior = ct_prior(world, cfg.prior, np.random.default_rng(0))
    np.testing.assert_array_equal(prior.occupancy, world.query_labels)
    assert prior.shown.all()
    # Its soft labels peak on the tumors: every tumor lattice point gets a label > ½.
    assert np.all(prior.soft_labels[world.query_labels] > 0.5)
    assert set(np.flatnonzero(world.query_labels)) <= set(prior.rows.tolist())


def test_prior_moves_drops_and_adds_lesions() -> None:
    scn = tiny_scenario()
    cfg = tiny_config(
        prior={
            "source": "ct",
            "registration_sigma_mm": 6.0,
            "min_detectable_diameter_mm": 200.0,
            "small_lesion_miss": 1.0,
        }
    )
    world = build_world(scn, cfg)
    prior = ct_prior(world, cfg.prior, np.random.default_rng(1))
    assert not prior.shown.any() and not prior.occupancy.any()  # every lesion dropped
    cfg2 = tiny_config(prior={"source": "ct", "registration_sigma_mm": 6.0, "false_lesions": 2})
    p2 = ct_prior(world, cfg2.prior, np.random.default_rng(1))
    assert len(p2.false_centres_mm) == 2
    moved = scn.truth.lookup(world.query_points_mm[p2.occupancy]) != LABEL_TUMOR
    assert moved.any()  # displaced tumors and false blobs show tumor on healthy tissue


def test_soft_labels_against_the_base_rate() -> None:
    y = soft_labels(np.array([0.01, 0.5, 0.001]), 0.01)
    assert y[0] == pytest.approx(0.5)
    assert y[1] == pytest.approx(0.99)
    # odds 0.001/0.999 against 0.01/0.99: 0.0991 → 0.0901
    assert y[2] == pytest.approx(
        (0.001 / 0.999) / (0.01 / 0.99) / (1 + 0.001 / 0.999 / (0.01 / 0.99))
    )


def test_prior_never_changes_the_oracle() -> None:
    scn = tiny_scenario()
    base = tiny_config()
    with_prior = tiny_config(prior={"source": "ct", "false_lesions": 2})
    a = run_episode(scn, "oracle", config=base, seed=3)
    b = run_episode(scn, "oracle", config=with_prior, seed=3)
    assert a.path == b.path and a.arc_length_mm == b.arc_length_mm
    assert a.detection_curve == b.detection_curve
    assert b.lesions and all(x["prior_shown"] is not None for x in b.lesions)
    assert all(x["prior_shown"] is None for x in a.lesions)


def test_prior_is_seeded_per_trial_and_shapes_the_map() -> None:
    scn = tiny_scenario()
    cfg = tiny_config(prior={"source": "ct"})
    world = build_world(scn, cfg)
    e1 = open_episode(world, "gain-rate", cfg, 0, seed=4)
    e2 = open_episode(world, "gain-rate", cfg, 0, seed=4)
    e3 = open_episode(world, "gain-rate", cfg, 0, seed=5)
    assert e1.prior is not None and e2.prior is not None and e3.prior is not None
    np.testing.assert_array_equal(e1.prior.displacement_mm, e2.prior.displacement_mm)
    assert not np.array_equal(e1.prior.displacement_mm, e3.prior.displacement_mm)
    occ, _ = e1.map.predict(world.phi, world.phi_sq)
    cold = open_episode(world, "gain-rate", tiny_config(), 0, seed=4)
    occ0, _ = cold.map.predict(world.phi, world.phi_sq)
    lab = world.query_labels
    assert occ[lab].mean() > occ0[lab].mean() + 0.1  # the CT raised the tumors' occupancy


# ---------------------------------------------------------------- per-lesion metrics
def test_lesion_records_and_summary() -> None:
    scn = tiny_scenario()
    res = run_episode(scn, "oracle", config=tiny_config(), seed=1)
    assert len(res.lesions) == len(scn.tumors)
    for x in res.lesions:
        assert x["found"] == (x["occupied_fraction"] >= 0.5)
        if x["found"]:
            assert 0.0 <= x["found_arc_mm"] <= res.total_length_mm + 1e-9
            assert x["localisation_error_mm"] < 10.0
    s = lesion_summary([{"lesions": res.lesions}])
    assert s["all"]["n"] == len(scn.tumors) and s["prior_missed"]["n"] == 0
    lo, hi = wilson_interval(9, 10)
    assert lo == pytest.approx(0.5958, abs=1e-3) and hi == pytest.approx(0.9821, abs=1e-3)


def test_negative_rate_marks_the_ct_healthy_tissue() -> None:
    cfg = tiny_config(prior={"source": "ct", "registration_sigma_mm": 0.0, "negative_rate": 0.002})
    world = build_world(tiny_scenario(), cfg)
    prior = ct_prior(world, cfg.prior, np.random.default_rng(0))
    assert len(prior.rows) == len(world.query_points_mm)  # every point gets a label
    healthy = prior.probability <= cfg.prior.min_probability
    np.testing.assert_allclose(prior.soft_labels[healthy], soft_labels(np.array([0.002]), 0.01)[0])
    assert np.all(prior.soft_labels[healthy] < 0.5)
    assert np.all(prior.soft_labels[world.query_labels] > 0.5)


def test_relative_probability_keeps_a_lesion_blurred_below_min_probability() -> None:
    """A lesion smaller than about twice the blur peaks under min_probability: alone, that
    threshold drops it from the map; relative_probability keeps its core."""
    scn = tiny_scenario()
    prior_cfg = {"source": "ct", "registration_sigma_mm": 0.0, "blur_mm": 10.0}
    cfg = tiny_config(prior={**prior_cfg, "relative_probability": 0.0})
    world = build_world(scn, cfg)
    plain = ct_prior(world, cfg.prior, np.random.default_rng(0))
    assert plain.probability.max() < cfg.prior.min_probability and len(plain.rows) == 0
    cfg2 = tiny_config(prior=prior_cfg)  # relative_probability 0.5, the default
    rel = ct_prior(world, cfg2.prior, np.random.default_rng(0))
    tumor = np.flatnonzero(world.query_labels)
    assert set(tumor.tolist()) <= set(rel.rows.tolist())  # the lesion reaches the map
    q, b = world.query_points_mm, rel.probability
    assert np.all(b[rel.rows] > cfg2.prior.base_rate)
    for i in rel.rows[:: max(1, len(rel.rows) // 50)]:  # each row: its lesion's core
        near = np.linalg.norm(q - q[i], axis=1) <= 20.0 + 1e-9
        assert b[i] > 0.5 * b[near].max() - 1e-12
    assert len(rel.rows) < 0.5 * len(q)  # not the halo
    assert np.all(rel.soft_labels[rel.rows] > 0.5)  # above the base rate: tumor evidence
    ep = open_episode(world, "gain-rate", cfg2, 0, 0)  # a map with the ½ prior
    ep.apply_prior(rel)
    occ, _ = ep.map.predict(world.phi[tumor])
    assert float(np.mean(occ)) > 0.5


def test_positive_weight_is_the_class_weight_of_tumor_evidence() -> None:
    scn = tiny_scenario()
    readings = np.array([1.0, 0.0, 0.5])
    out = {}
    for k in (1.0, 10.0):
        for evidence in ("per-point", "per-look"):
            cfg = tiny_config(map={"positive_weight": k, "evidence": evidence})
            ep = open_episode(build_world(scn, cfg), "ours", cfg, 0, 0)
            seen = np.flatnonzero(~ep.observed)[:3].astype(np.int64)  # not seen yet
            ids, labels, w = ep.look_weights(seen, readings)
            np.testing.assert_array_equal(ids, seen)
            np.testing.assert_array_equal(labels, readings)
            out[k, evidence] = w
    for evidence in ("per-point", "per-look"):
        # a tumor reading weighs k times as much, a healthy one the same, a soft one between
        np.testing.assert_allclose(out[10.0, evidence] / out[1.0, evidence], [10.0, 1.0, 5.5])
    np.testing.assert_allclose(out[1.0, "per-point"], [25.0, 25.0, 25.0])
    assert preset("paper").map.positive_weight == 1.0


def test_ct_labels_sit_on_the_map_prior_odds() -> None:
    """Over a map whose own prior is π (gain-lesion's map_prior_mean), a CT label y (the
    CT's odds against the base rate) enters as σ(logit y + logit π): y = ½ says π."""
    cfg = tiny_config(
        prior={"source": "ct", "registration_sigma_mm": 0.0},
        methods={"gain_lesion": {"map_prior_mean": -1.0}},
    )
    world = build_world(tiny_scenario(), cfg)
    ep = open_episode(world, "gain-lesion", cfg, 0, seed=4)
    assert ep.prior is not None and ep.map_prior is not None and len(ep.prior.rows)
    rows, pi = ep.prior.rows, ep.map_prior[ep.prior.rows]
    y = ep.prior.soft_labels[rows]
    expect = 1.0 / (1.0 + np.exp(-(np.log(y / (1 - y)) + np.log(pi / (1 - pi)))))
    fresh = world.new_map(ep.map.config)
    fresh.update(world.phi[rows], expect, weights=np.full(len(rows), cfg.prior.confidence))
    np.testing.assert_allclose(ep.map.mean, fresh.mean, atol=1e-5)  # CG to its tolerance
    cold = open_episode(world, "gain-lesion", cfg.replace(prior={"source": "none"}), 0, seed=4)
    occ, _ = ep.map.predict(world.phi, world.phi_sq)
    occ0, _ = cold.map.predict(world.phi, world.phi_sq)
    lab = world.query_labels
    assert occ[lab].mean() > occ0[lab].mean() + 0.1  # the CT still raises the tumors
