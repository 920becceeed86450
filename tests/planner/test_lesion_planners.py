"""gain-lesion (issue 10): the sensor's readings in the planner's context, the evidence,
visibility and lesion weights; the isotropic hinge layout."""

import numpy as np
import pytest

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.episode import run_episode
from anatomap.planner.episode.loop import open_episode
from anatomap.planner.planning.base import PlanContext
from anatomap.planner.planning.lesion import GainLesion
from anatomap.planner.sensing.world import World, build_world
from anatomap.planner.stopping import dilate_points
from anatomap.planner.testing import tiny_config, tiny_scenario


def _ctx(world: World, cfg: EpisodeConfig, *, observed=None, positive=None, occ=None):
    q = len(world.query_points_mm)
    return PlanContext(
        geometry=world.geometry,
        config=cfg,
        g=np.zeros(world.graph.n),
        occupancy=np.full(q, 0.5) if occ is None else occ,
        observed=np.zeros(q, bool) if observed is None else observed,
        ei=np.zeros(q),
        positive=positive,
    )


def test_positive_record_is_the_readings_of_the_noiseless_sensor():
    scn, cfg = tiny_scenario(), tiny_config()
    world = build_world(scn, cfg)
    ep = open_episode(world, "gain-lesion", cfg, 0, seed=1)
    for _ in range(6):
        if ep.done or ep.plan() is None:
            break
        ep.advance()
    looked = ep.look_count > 0
    assert looked.any()
    # Noiseless: a point's readings are its truth label, so positive = seen ∧ tumor.
    np.testing.assert_array_equal(ep.positive, looked & world.query_labels)
    np.testing.assert_array_equal(looked, ep.observed)
    assert ep.context().positive is ep.positive


def test_dilate_points_matches_a_distance_query():
    world = World(tiny_scenario(), tiny_config())
    rng = np.random.default_rng(2)
    q = len(world.query_points_mm)
    marked = rng.random(q) < 0.02
    pts = world.query_points_mm
    for r in (0.0, 4.0, 6.5, 9.0):
        got = dilate_points(world.geometry, marked, r)
        d = np.linalg.norm(pts[:, None, :] - pts[marked][None, :, :], axis=2).min(axis=1)
        np.testing.assert_array_equal(got, d <= r + 1e-6)


def test_gain_lesion_values_the_unsensed_rest_of_a_read_lesion():
    cfg = tiny_config()
    world = World(tiny_scenario(), cfg)
    q = len(world.query_points_mm)
    pts = world.query_points_mm
    centre = pts[q // 2]
    d = np.linalg.norm(pts - centre, axis=1)
    observed = d < 3.0
    positive = observed.copy()  # a lesion read as tumor at its sensed core
    # The map has not resolved it: occupancy 0.02 all around (as on phantom lits-5).
    occ = np.full(q, 0.02)
    cfg = cfg.replace(methods={"gain_lesion": {"floor": "off"}})
    planner = GainLesion(cfg)
    vq = cfg.map.lattice_mm**3
    s = cfg.methods.gain_lesion
    w = planner.weights(_ctx(world, cfg, observed=observed, positive=positive, occ=occ))
    near = (d <= s.evidence_radius_mm) & ~observed  # within R of the (read) centre
    # Sensed points carry nothing; their unsensed neighbours at least the evidence value.
    assert np.all(w[observed] == 0.0)
    assert np.all(w[near] >= s.evidence_probability * vq - 1e-9)
    far = d > 30.0
    assert np.all(w[far] < 0.01 * vq)
    # Without a reading record it is gain-lookahead's weight.
    w0 = planner.weights(_ctx(world, cfg, observed=observed, positive=None, occ=occ))
    assert np.all(w0[near] < 0.01 * vq)


def test_gain_lesion_reaches_the_target_on_the_tiny_scenario():
    res = run_episode(tiny_scenario(), "gain-lesion", config=tiny_config(), seed=3)
    assert res.reached and res.stop_reason == "target"


def test_visibility_weights_favour_points_few_cones_see():
    cfg = tiny_config().replace(methods={"gain_lesion": {"visibility_exponent": 1.0}})
    world = World(tiny_scenario(), cfg)
    q = len(world.query_points_mm)
    planner = GainLesion(cfg)
    w = planner.weights(_ctx(world, cfg, positive=np.zeros(q, bool)))
    counts = np.diff(world.incidence_csc.indptr)
    # Uninformed map: every point is worth base-rate volume × median count / count.
    expected = (
        cfg.methods.gain_lesion.base_rate
        * cfg.map.lattice_mm**3
        * np.median(counts)
        / np.maximum(counts, 1)
    )
    np.testing.assert_allclose(w, expected, rtol=1e-9)


def test_isotropic_hinge_layout_keeps_the_count_and_evens_the_spacing():
    from anatomap.planner.config import MapConfig
    from anatomap.planner.mapping.hilbert_map import HilbertMap

    def hinge_shape(lo, hi, cfg):
        return cfg.lattice_shape(tuple(float(e) for e in np.asarray(hi) - np.asarray(lo)))

    lo, hi = np.zeros(3), np.array([150.0, 71.0, 150.0])
    assert hinge_shape(lo, hi, MapConfig()) == (17, 17, 12)  # as given (the paper)
    iso = MapConfig(hinge_layout="isotropic")
    shape = hinge_shape(lo, hi, iso)
    assert np.prod(shape) <= 17 * 17 * 12 and np.prod(shape) > 0.85 * 17 * 17 * 12
    hmap = HilbertMap(lo, hi, iso)
    assert hmap.shape == shape and hmap.n_hinges == np.prod(shape)
    assert hmap.spacing_mm.max() / hmap.spacing_mm.min() < 1.15
    # A degenerate box still gets 2..64 per axis.
    tiny = hinge_shape(lo, np.array([1000.0, 1.0, 1.0]), iso)
    assert all(2 <= n <= 64 for n in tiny) and np.prod(tiny) <= 17 * 17 * 12
    for odd in ([np.nan, 1.0, 1.0], [np.inf, 1e300, -5.0]):  # the work estimate's inputs
        shape = iso.lattice_shape(tuple(odd))
        assert all(2 <= n <= 64 for n in shape) and np.prod(shape) <= 17 * 17 * 12


def test_floor_values_unsensed_tissue_at_least_at_the_base_rate():
    cfg = tiny_config()
    world = World(tiny_scenario(), cfg)
    q = len(world.query_points_mm)
    vq = cfg.map.lattice_mm**3
    rho = cfg.methods.gain_lesion.base_rate
    observed = np.zeros(q, bool)
    observed[: q // 3] = True
    occ = np.full(q, 0.02)  # the map's smoothing says "healthy" next to sensed tissue
    occ[-5:] = 0.9  # and "tumor" somewhere
    ctx = _ctx(world, cfg, observed=observed, positive=np.zeros(q, bool), occ=occ)
    w_all = GainLesion(cfg).weights(ctx)  # the default floor: all
    assert cfg.methods.gain_lesion.floor == "all"
    np.testing.assert_allclose(w_all[~observed][:-5], rho * vq)
    from anatomap.planner.mapping.information import calibrate

    np.testing.assert_allclose(w_all[-5:], calibrate(np.full(5, 0.9), rho) * vq)  # > ρ
    assert np.all(w_all[observed] == 0.0)
    off = cfg.replace(methods={"gain_lesion": {"floor": "off"}})
    w_off = GainLesion(off).weights(ctx)
    assert np.all(w_off[~observed][:-5] < 0.001 * vq)
    hide = cfg.replace(methods={"gain_lesion": {"floor": "hideable"}})
    from anatomap.planner.stopping import hideable_points

    h = hideable_points(world.geometry, observed, cfg.stop.min_tumor_radius_mm)
    w_h = GainLesion(hide).weights(ctx)
    free = ~observed & (occ < 0.5)
    np.testing.assert_allclose(w_h[free & h], rho * vq)
    np.testing.assert_allclose(w_h[free & ~h], w_off[free & ~h])


def test_gain_lesion_settings_it_cannot_honour_are_refused():
    from anatomap.planner.errors import ConfigError

    with pytest.raises((ConfigError, ValueError), match="occupancy mass"):
        EpisodeConfig().replace(methods={"gain_lesion": {"weight": "ei"}})


def test_gain_lesion_hideable_option_masks_like_gain_lookahead():
    from anatomap.planner.planning.informed import hideable_weights

    cfg = tiny_config().replace(methods={"gain_lesion": {"hideable": True, "floor": "off"}})
    world = World(tiny_scenario(), cfg)
    q = len(world.query_points_mm)
    observed = np.zeros(q, bool)
    observed[::2] = True  # thin gaps everywhere: little can hide
    ctx = _ctx(world, cfg, observed=observed, positive=np.zeros(q, bool))
    plain = GainLesion(tiny_config().replace(methods={"gain_lesion": {"floor": "off"}}))
    s = cfg.methods.gain_lesion
    expected = hideable_weights(ctx, plain.weights(ctx), s.evidence, s.base_rate)
    np.testing.assert_array_equal(GainLesion(cfg).weights(ctx), expected)


def test_map_positive_probability_trusts_the_map_where_it_says_tumor():
    cfg = tiny_config()
    world = World(tiny_scenario(), cfg)
    pts = world.query_points_mm
    q = len(pts)
    vq = cfg.map.lattice_mm**3
    rho = cfg.methods.gain_lesion.base_rate
    d = np.linalg.norm(pts - pts[q // 2], axis=1)
    positive = d < 3.0  # a lesion read as tumor at one place
    observed = positive.copy()
    occ = np.full(q, 0.02)
    hi = (d > 8.0) & (d < 14.0)  # the map's extrapolation beside it: above ½, unsensed
    far = d > 40.0
    occ[hi] = 0.9
    occ[far] = 0.8  # and, far from any reading, e.g. a CT blob
    ctx = _ctx(world, cfg, observed=observed, positive=positive, occ=occ)
    from anatomap.planner.mapping.information import calibrate

    base = GainLesion(cfg).weights(ctx)  # off by default: the calibrated value (0.08)
    np.testing.assert_allclose(base[hi], calibrate(np.full(hi.sum(), 0.9), rho) * vq)
    on = cfg.replace(methods={"gain_lesion": {"map_positive_probability": 0.5}})
    w = GainLesion(on).weights(ctx)
    np.testing.assert_allclose(w[hi], 0.5 * vq)
    np.testing.assert_allclose(w[far], 0.5 * vq)
    assert np.all(w[observed] == 0.0)
    low = ~observed & ~hi & ~far & (d > 8.0)
    np.testing.assert_allclose(w[low], base[low])  # the rest is untouched


def test_gain_lesion_brings_its_own_map_prior():
    # methods.gain_lesion.map_prior_mean: gain-lesion's episodes build their map with that
    # weight prior mean; other methods keep the run's; the planner sees the map's prior.
    cfg = tiny_config(methods={"gain_lesion": {"map_prior_mean": -0.5, "floor": "off"}})
    world = build_world(tiny_scenario(), cfg)
    ep = open_episode(world, "gain-lesion", cfg, 0, seed=1)
    assert ep.map.config.prior_mean == -0.5
    ctx = ep.context()
    prior = ctx.map_prior
    assert prior is not None and np.all(prior < 0.5)
    np.testing.assert_allclose(prior, ep.map.predict(world.phi, world.phi_sq)[0])
    np.testing.assert_array_equal(ctx.occupancy, prior)  # before any data: the prior
    other = open_episode(world, "ours", cfg, 0, seed=1)
    assert other.map.config.prior_mean == 0.0 and other.context().map_prior is None
    # Tissue where the map still says its prior is worth the base rate (without the
    # floor); read as if the prior were ½ it would be worth less.
    planner = GainLesion(cfg)
    vq = cfg.map.lattice_mm**3
    rho = cfg.methods.gain_lesion.base_rate
    free = ~ctx.observed  # the start pose's looks are not yet in the map
    assert free.sum() > 0.9 * len(free)
    np.testing.assert_allclose(planner.weights(ctx)[free], rho * vq)
    assert np.all(planner.weights(_ctx(world, cfg, occ=prior.copy())) < 0.9 * rho * vq)
    res = run_episode(tiny_scenario(), "gain-lesion", config=cfg, seed=3)
    assert res.reached


def test_gain_lesion_map_prior_follows_the_sensor():
    # With a noisy sensor gain-lesion's map takes noisy_map_prior_mean (default null: the
    # run's map.prior_mean, the paper's ½), not the noiseless sensor's map_prior_mean.
    noisy = {"miss_rate_surface": 0.05, "miss_rate_deep": 0.3, "false_positive_rate": 0.02}
    cfg = tiny_config(sensor=noisy)
    assert cfg.sensor.noisy and cfg.methods.gain_lesion.map_prior_mean == -1.0
    world = build_world(tiny_scenario(), cfg)
    ep = open_episode(world, "gain-lesion", cfg, 0, seed=1)
    assert ep.map.config.prior_mean == 0.0 and ep.context().map_prior is None
    set_noisy = cfg.replace(methods={"gain_lesion": {"noisy_map_prior_mean": -0.5}})
    ep = open_episode(world, "gain-lesion", set_noisy, 0, seed=1)
    assert ep.map.config.prior_mean == -0.5
    quiet = tiny_config(methods={"gain_lesion": {"noisy_map_prior_mean": -0.5}})
    assert not quiet.sensor.noisy
    ep = open_episode(build_world(tiny_scenario(), quiet), "gain-lesion", quiet, 0, seed=1)
    assert ep.map.config.prior_mean == -1.0  # noiseless: map_prior_mean


def test_a_planner_map_must_keep_the_world_lattice():
    from anatomap.planner.errors import ConfigError

    cfg = tiny_config()
    world = World(tiny_scenario(), cfg)
    with pytest.raises(ConfigError, match="lattice and kernel"):
        world.new_map(cfg.map.model_copy(update={"hinges": (8, 8, 6)}))
    assert world.new_map(cfg.map.model_copy(update={"prior_mean": -1.0})).mean[0] == -1.0


def test_found_lesions_can_count_alike():
    # Issue 11 (off by default): methods.gain_lesion.found_lesion_diameter_mm values the
    # rest of a found lesion as the rest of one of that diameter (the detection measure
    # counts lesions alike): its evidence weights × min(cap, V_ref / V_read), V_read =
    # its readings × lattice volume.
    base = tiny_config(methods={"gain_lesion": {"floor": "off"}})
    assert base.methods.gain_lesion.found_lesion_diameter_mm is None
    on = tiny_config(methods={"gain_lesion": {"floor": "off", "found_lesion_diameter_mm": 20}})
    world = World(tiny_scenario(), base)
    pts = world.query_points_mm
    q = len(pts)
    sp = base.map.lattice_mm
    # Two lesions far apart: A read at one lattice point, B at the 7 of a lattice cross.
    a = int(np.argmin(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))
    d_a = np.linalg.norm(pts - pts[a], axis=1)
    b = int(np.argmax(d_a))
    d_b = np.linalg.norm(pts - pts[b], axis=1)
    positive = (d_a < 0.1) | (d_b < sp + 0.1)
    n_b = int((d_b < sp + 0.1).sum())
    assert positive[a] and 2 <= n_b <= 7 and d_a[b] > 40.0
    observed = positive.copy()
    occ = np.full(q, 0.02)

    def weights(cfg):
        ctx = _ctx(world, cfg, observed=observed, positive=positive, occ=occ)
        return GainLesion(cfg).weights(ctx)

    w_on, w_vol = weights(on), weights(base)
    s = on.methods.gain_lesion
    v_ref = np.pi / 6.0 * 20.0**3
    scale_a = min(s.found_lesion_max_scale, v_ref / sp**3)  # 65.4 (the cap is 100)
    scale_b = min(s.found_lesion_max_scale, v_ref / (n_b * sp**3))
    assert scale_a == pytest.approx(v_ref / sp**3) and 1.0 < scale_b < scale_a
    rest = dilate_points(world.geometry, positive, s.evidence_radius_mm) & ~observed
    rest_a = rest & (d_a < d_b)
    rest_b = rest & ~rest_a
    assert rest_a.any() and rest_b.any()
    np.testing.assert_allclose(w_on[rest_a], scale_a * w_vol[rest_a])
    np.testing.assert_allclose(w_on[rest_b], scale_b * w_vol[rest_b])
    np.testing.assert_array_equal(w_on[~rest], w_vol[~rest])
    # The cap binds a lesion read at one point.
    capped = tiny_config(
        methods={
            "gain_lesion": {
                "floor": "off",
                "found_lesion_diameter_mm": 20,
                "found_lesion_max_scale": 10,
            }
        }
    )
    np.testing.assert_allclose(weights(capped)[rest_a], 10.0 * w_vol[rest_a])
