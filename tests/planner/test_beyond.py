"""Beyond the paper (issue 5): information measure, map stop rule, boustrophedon coverage."""

import dataclasses
import itertools

import numpy as np
import pytest
from scipy import sparse

from anatomap.planner.config import EpisodeConfig, StopConfig
from anatomap.planner.episode import Episode, run_episode
from anatomap.planner.errors import ConfigError
from anatomap.planner.geometry.cone import Cone
from anatomap.planner.mapping.information import (
    calibrate,
    expected_new_volume,
    path_new_volume,
    unobserved_weights,
)
from anatomap.planner.planning import make_planner
from anatomap.planner.planning.coverage import (
    Boustrophedon,
    sweep_lines,
    sweep_route,
    sweep_spacing_mm,
)
from anatomap.planner.scenario import Workspace, grid_edges
from anatomap.planner.sensing.world import World
from anatomap.planner.stopping import map_stop_measures, prior_stop_measures
from anatomap.planner.testing import tiny_config, tiny_scenario

# A hand-worked case: 4 lattice points, 2 cones; vertex 0 sees {0, 1}, vertex 1 sees
# {1, 2, 3}; point 1 is already observed; a lattice point stands for 4³ = 64 mm³.
INC = sparse.csr_matrix(np.array([[1, 1, 0, 0], [0, 1, 1, 1]], dtype=bool))
OCC = np.array([0.2, 0.5, 0.9, 1.0])
OBS = np.array([False, True, False, False])


def test_expected_new_volume_hand_worked():
    np.testing.assert_allclose(unobserved_weights(OCC, OBS, 64.0), [12.8, 0.0, 57.6, 64.0])
    # G(0) = 0.2·64 (point 1 is sensed); G(1) = (0.9 + 1.0)·64.
    np.testing.assert_allclose(expected_new_volume(INC, OCC, OBS, 64.0), [12.8, 121.6])
    # The union of both cones counts point 2 and 3 once: (0.2 + 0.9 + 1.0)·64.
    w = unobserved_weights(OCC, OBS, 64.0)
    assert path_new_volume(INC, [0, 1, 1, 0], w) == pytest.approx(134.4)
    assert path_new_volume(INC, [], w) == 0.0
    assert map_stop_measures(INC, OCC, OBS, 64.0) == pytest.approx((134.4, 121.6))


def test_calibration_swaps_the_prior_odds():
    # μ = ½ (nothing known) becomes the base rate; odds 9 × (1/9) = 1 → ½.
    np.testing.assert_allclose(calibrate(np.array([0.5, 0.9]), 0.1), [0.1, 0.5])
    np.testing.assert_allclose(calibrate(OCC, 0.5), np.clip(OCC, 0, 1 - 1e-12))
    w = unobserved_weights(OCC, OBS, 1.0, base_rate=0.1)
    assert w[1] == 0.0 and w[2] == pytest.approx(0.5)
    # A map whose prior is π (not ½): μ = π is "nothing known" and becomes ρ; μ = 0.5
    # against π = 0.25 is odds 3 × (1/9) = 1/3 → ¼.
    pi = np.array([0.25, 0.25, 0.4])
    np.testing.assert_allclose(calibrate(np.array([0.25, 0.5, 0.4]), 0.1, pi), [0.1, 0.25, 0.1])
    np.testing.assert_allclose(calibrate(OCC, 0.5, np.full(len(OCC), 0.5)), calibrate(OCC, 0.5))
    w = unobserved_weights(
        np.array([0.25, 0.5]), np.zeros(2, bool), 2.0, base_rate=0.1, prior=np.array([0.25, 0.25])
    )
    np.testing.assert_allclose(w, [0.2, 0.5])


@pytest.mark.parametrize(
    "field, value", [("map_residual", -0.1), ("map_cone", float("nan")), ("map_cone", 2.0)]
)
def test_stop_thresholds_validated(field, value):
    with pytest.raises(ConfigError, match=rf"stop\.{field}"):
        EpisodeConfig.from_dict({"stop": {field: value}})


def test_map_rule_stops_when_everything_is_sensed():
    scn = tiny_scenario()
    cfg = tiny_config(stop={"rule": "map"})
    world = World(scn, cfg)
    vq = cfg.map.lattice_mm**3
    ref = prior_stop_measures(world.incidence, vq)
    ep = Episode(world, cfg, make_planner("ours", cfg), 0)
    # Nothing sensed: both measures at their prior value, the rule says go on.
    resid, cone = map_stop_measures(world.incidence, ep.occ, ep.observed, vq)
    assert resid / ref[0] == pytest.approx(1.0) and cone / ref[1] >= 1.0  # best ≥ mean cone
    assert not cfg.stop.map_says_done(resid / ref[0], cone / ref[1])
    # Every lattice point sensed (and absorbed by the map): nothing left, stop.
    everything = np.arange(len(world.query_points_mm))
    ep.observed[:] = True
    labels = world.query_labels[everything].astype(np.float64)
    ep.pending.append((everything, labels, np.ones(len(everything))))
    ep.update_map()
    ep.evaluate_ei()
    resid, cone = map_stop_measures(world.incidence, ep.occ, ep.observed, vq)
    assert resid == 0.0 and cone == 0.0
    assert cfg.stop.map_says_done(resid / ref[0], cone / ref[1])


def test_map_rule_ends_a_sweep_that_sensed_everything():
    scn = tiny_scenario()
    stop = {"rule": "map", "map_residual": 0.05, "map_cone": 0.05}
    res = run_episode(scn, "boustrophedon", config=tiny_config(stop=stop), start_vertex=0)
    assert res.stop_reason == "map"
    assert res.reached and res.crossed_target and res.detection_fraction >= 0.95
    assert res.total_length_mm >= res.arc_length_mm


def test_map_rule_runs_past_the_target():
    scn = tiny_scenario()
    oracle = run_episode(scn, "gain-rate", config=tiny_config(), seed=3)
    # Strict enough for the tiny patch: only the best-cone test, 1 % of a cone's prior.
    stop = {"rule": "map", "map_residual": 1.0, "map_cone": 0.01}
    mapped = run_episode(scn, "gain-rate", config=tiny_config(stop=stop), seed=3)
    assert oracle.stop_reason == "target"
    # Same trajectory up to the crossing, so the same length to the target ...
    assert mapped.arc_length_mm == pytest.approx(oracle.arc_length_mm)
    # ... then the map rule keeps going until the map says little is left.
    assert mapped.total_length_mm >= mapped.arc_length_mm
    assert mapped.stop_reason in ("map", "stuck") and mapped.reached
    assert mapped.detection_fraction >= oracle.detection_fraction


def _route_checks(world: World, route: list[int], spacing_mm: float) -> None:
    adj = {(int(a), int(b)) for a, b in world.edges} | {(int(b), int(a)) for a, b in world.edges}
    assert all((u, v) in adj for u, v in itertools.pairwise(route))
    # Every vertex is within half a first-pass spacing (plus a grid step) of the route.
    pos = world.positions_mm
    d = np.linalg.norm(pos[:, None, :] - pos[np.unique(route)][None, :, :], axis=2).min(axis=1)
    pitch = float(np.median(world.edge_lengths_mm))
    assert d.max() <= spacing_mm / 2 + pitch


def test_boustrophedon_covers_the_whole_workspace():
    scn = tiny_scenario()
    cfg = tiny_config()
    world = World(scn, cfg)
    spacing = sweep_spacing_mm(50.0, 30.0, depth_fraction=0.6, overlap=0.9)
    assert spacing == pytest.approx(2 * 0.9 * 30.0 * np.tan(np.radians(30.0)))
    route = sweep_route(world, 7, spacing_mm=spacing)
    assert route[0] == 7
    _route_checks(world, route, spacing)
    # Both passes together put a line within a quarter spacing of every grid row.
    _axis, passes = sweep_lines(scn.workspace.grid_ij, 6)
    rows = np.arange(25)
    lines = np.array(passes[0] + passes[1])
    assert np.abs(rows[:, None] - lines[None, :]).min(axis=1).max() <= 2


def test_boustrophedon_on_an_irregular_workspace():
    scn = tiny_scenario()
    ws = scn.workspace
    i, j = ws.grid_ij[:, 0], ws.grid_ij[:, 1]
    hole = (i >= 8) & (i <= 14) & (j >= 6) & (j <= 12)
    notch = (i <= 4) & (j >= 18)
    keep = np.flatnonzero(~(hole | notch))
    gij = ws.grid_ij[keep]
    edges, lengths = grid_edges(gij, ws.positions_mm[keep])
    ws2 = Workspace(ws.positions_mm[keep], ws.normals[keep], edges, lengths, gij)
    scn2 = dataclasses.replace(scn, id="tiny-irregular", workspace=ws2)
    cfg = tiny_config()
    world = World(scn2, cfg)
    spacing = sweep_spacing_mm(50.0, 30.0, depth_fraction=0.6, overlap=0.9)
    route = sweep_route(world, 0, spacing_mm=spacing)
    _route_checks(world, route, spacing)
    # Through the planner interface: chunks of at most the replanning length.
    res = run_episode(scn2, "boustrophedon", config=cfg, start_vertex=0, world=world)
    assert res.reached, res.stop_reason


def test_boustrophedon_chunks_follow_the_route():
    scn = tiny_scenario()
    cfg = EpisodeConfig.from_dict(tiny_config().to_dict())
    world = World(scn, cfg)
    planner = Boustrophedon(cfg)
    from anatomap.planner.planning.base import PlanContext

    q = len(world.query_points_mm)
    ctx = PlanContext(
        geometry=world.geometry,
        config=cfg,
        g=np.zeros(world.graph.n),
        occupancy=np.full(q, 0.5),
        observed=np.zeros(q, bool),
        ei=np.zeros(q),
    )
    current, walked = 3, [3]
    for _ in range(500):
        path, goal = planner.next_path(ctx, current)
        if len(path) < 2:
            break
        assert path[0] == current and goal == path[-1]
        length = np.linalg.norm(np.diff(world.positions_mm[path], axis=0), axis=1).sum()
        longest = world.edge_lengths_mm.max()
        assert length < cfg.planner.replan_mm + longest
        walked += path[1:]
        current = path[-1]
    assert walked == planner._route
    assert Cone().radius_mm > 0


def _map_ctx(world, occupancy, observed):
    """A planner context on a hand-built world: map values only, no truth."""
    from anatomap.planner.planning.base import PlanContext

    return PlanContext(
        geometry=world,
        config=EpisodeConfig(),
        g=np.zeros(len(occupancy)),
        occupancy=occupancy,
        observed=observed,
        ei=np.zeros(len(occupancy)),
    )


def _fork_world():
    """A hand-built fork: the probe at c = (0, 0); a dead end a = (-10, 0) with 0.5 of
    value; b1 = (10, 0) with 0.4 and b2 = (10, 10) with 0.4, b2 also joined straight to
    c (14.1 mm). Each vertex's cone sees exactly its own lattice point."""
    from types import SimpleNamespace

    from anatomap.planner.search import Graph

    pos = np.array([[0, 0, 0], [-10, 0, 0], [10, 0, 0], [10, 10, 0]], dtype=float)
    edges = np.array([[0, 1], [0, 2], [2, 3], [0, 3]])
    lengths = np.linalg.norm(pos[edges[:, 0]] - pos[edges[:, 1]], axis=1)
    inc = sparse.identity(4, dtype=bool, format="csr")
    graph = Graph(4, edges)
    world = SimpleNamespace(
        positions_mm=pos,
        edges=edges,
        edge_lengths_mm=lengths,
        graph=graph,
        distance_matrix=graph.matrix(lengths),
        incidence=inc,
        incidence_csc=inc.tocsc(),
    )
    occ = np.array([0.0, 0.5, 0.4, 0.4])  # value per point, with base_rate ½ = identity
    return _map_ctx(world, occ, np.zeros(4, bool))


def test_lookahead_prefers_the_goal_that_opens_a_second_one():
    from anatomap.planner.planning.informed import GainLookahead, GainRate

    ctx = _fork_world()
    # base_rate ½: the calibration is the identity, so the values are the occupancies.
    cfg = EpisodeConfig().replace(
        methods={"gain_rate": {"base_rate": 0.5}, "gain_lookahead": {"base_rate": 0.5}}
    )
    greedy, ahead = GainRate(cfg), GainLookahead(cfg)
    # One step (c = 10 mm): a = 0.5/20 = 0.025 beats b1 = 0.4/20 and b2 = 0.4/24.1.
    assert greedy.next_path(ctx, 0) == ([0, 1], 1)
    # Pairs: b1 then b2 = 0.8/30 = 0.0267 beats a alone (0.025) and a then b1
    # (0.9/40 = 0.0225): the lookahead goes to b1, leaving b2 next door.
    assert ahead.next_path(ctx, 0) == ([0, 2], 2)
    # Nothing left to sense: both are stuck at the current vertex.
    ctx.observed[:] = True
    assert greedy.next_path(ctx, 0) == ([0], 0) and ahead.next_path(ctx, 0) == ([0], 0)


def test_lookahead_second_step_gain_equals_recomputation():
    from anatomap.planner.mapping.information import cone_union as _cone_union

    world = World(tiny_scenario(), tiny_config())
    rng = np.random.default_rng(0)
    w = rng.random(world.incidence.shape[1])
    path = [0, 1, 2, 27]
    seen = _cone_union(world.incidence, path)
    w2 = w.copy()
    w2[seen] = 0.0
    gain = np.asarray(world.incidence @ w).ravel()
    fast = gain - np.asarray(world.incidence_csc[:, seen] @ w[seen]).ravel()
    np.testing.assert_allclose(fast, np.asarray(world.incidence @ w2).ravel(), atol=1e-9)


def test_lookahead_episode_reaches_the_target():
    res = run_episode(tiny_scenario(), "gain-lookahead", config=tiny_config(), seed=3)
    assert res.reached and res.stop_reason == "target"
    steps = set(zip(res.path, res.path[1:], strict=False))
    edges = {tuple(e) for e in tiny_scenario().workspace.edges.tolist()}
    assert all((u, v) in edges or (v, u) in edges for u, v in steps if u != v)


def _block_world(shape=(7, 7, 7), spacing=4.0):
    from types import SimpleNamespace

    from anatomap.planner.geometry.cone import LatticeIndex

    ids = np.arange(int(np.prod(shape))).reshape(shape)
    lattice = LatticeIndex(np.zeros(3), spacing, ids)
    return SimpleNamespace(lattice=lattice), ids


def test_hideable_points_hand_worked():
    from anatomap.planner.stopping import hideable_points

    world, ids = _block_world()
    q = ids.size
    obs = np.zeros(q, bool)
    # Nothing sensed: the 4 mm ball is the 6-neighbour star, so the centres are the
    # 5³ = 125 interior cells and the opening adds the 6 × 5² = 150 face cells; the
    # 12 × 5 edge cells and 8 corners lie in no star inside the block.
    hide = hideable_points(world, obs, 4.0)
    assert hide.sum() == 125 + 150 == q - 60 - 8
    # A 1-cell unobserved slab between sensed tissue cannot hide a 4 mm tumor ...
    obs[:] = True
    obs[ids[:, :, 3].ravel()] = False
    assert not hideable_points(world, obs, 4.0).any()
    # ... a 3-cell slab can (its middle layer holds the centres), but not a 9 mm tumor.
    obs[ids[:, :, 2:5].ravel()] = False
    assert hideable_points(world, obs, 4.0).sum() > 0
    assert not hideable_points(world, obs, 9.0).any()
    # Everything sensed: nothing can hide.
    obs[:] = True
    assert not hideable_points(world, obs, 4.0).any()
    # Cells outside the lattice (id -1) count as sensed.
    ids2 = ids.copy()
    ids2[3, 3, 3] = -1
    world.lattice = type(world.lattice)(world.lattice.origin_mm, world.lattice.spacing_mm, ids2)
    obs2 = np.zeros(q, bool)
    assert not hideable_points(world, obs2, 4.0)[ids[3, 3, 3]]


def test_hideable_threshold_in_the_map_rule():
    stop = StopConfig(rule="map", map_residual=1.0, map_cone=1.0, map_hideable=0.1)
    assert stop.map_says_done(0.5, 0.5, 0.05) and not stop.map_says_done(0.5, 0.5, 0.2)
    assert StopConfig(rule="map", map_residual=1.0, map_cone=1.0).map_says_done(0.5, 0.5, 0.9)
    with pytest.raises(ConfigError, match=r"stop\.min_tumor_radius_mm"):
        EpisodeConfig().replace(stop={"min_tumor_radius_mm": 0.0})


def test_gain_hideable_weights_skip_thin_gaps_but_keep_evidence():
    from anatomap.planner.mapping.information import calibrate
    from anatomap.planner.planning.informed import GainHideable

    world, ids = _block_world()
    q = ids.size
    observed = np.ones(q, bool)
    observed[ids[:, :, 3].ravel()] = False  # a 1-cell gap: hides no 4 mm tumor
    observed[ids[1:6, 1:6, 4:7].ravel()] = False  # a 5×5×3 pocket above the gap
    occ = np.full(q, 0.5)
    occ[ids[3, 0, 3]] = 0.99  # evidence in the thin gap (next to a found tumor)
    ctx = _map_ctx(world, occ, observed)
    planner = GainHideable(EpisodeConfig())
    w = planner.weights(ctx)
    vq = 4.0**3
    mu = calibrate(occ, planner.settings.base_rate)
    assert w[ids[3, 0, 3]] == pytest.approx(mu[ids[3, 0, 3]] * vq)  # evidence kept
    assert w[ids[0, 6, 3]] == 0.0  # thin gap, no evidence: nothing can hide there
    assert w[ids[3, 3, 5]] == pytest.approx(mu[ids[3, 3, 5]] * vq)  # inside the pocket
    assert (w[observed] == 0).all()


def test_gain_hideable_falls_back_when_nothing_can_hide():
    from anatomap.planner.planning.informed import GainHideable, GainRate

    world, ids = _block_world()
    observed = np.ones(ids.size, bool)
    observed[ids[:, :, 3].ravel()] = False  # only a thin gap is left, no evidence
    ctx = _map_ctx(world, np.full(ids.size, 0.5), observed)
    w = GainHideable(EpisodeConfig()).weights(ctx)
    np.testing.assert_allclose(w, GainRate(EpisodeConfig()).weights(ctx))
    assert (w[~observed] > 0).all()
