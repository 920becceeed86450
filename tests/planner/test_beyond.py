"""Beyond the paper (issue 5): information measure, map stop rule, boustrophedon coverage."""

import dataclasses
import itertools

import numpy as np
import pytest
from scipy import sparse

from planner.config import EpisodeConfig, StopConfig
from planner.coverage import Boustrophedon, sweep_lines, sweep_route, sweep_spacing_mm
from planner.episode import _Episode, run_episode
from planner.errors import ConfigError
from planner.informed import (
    calibrate,
    expected_new_volume,
    map_stop_measures,
    path_new_volume,
    prior_stop_measures,
    unobserved_weights,
)
from planner.scenario import Workspace, grid_edges
from planner.sensor import Cone
from planner.testing import tiny_config, tiny_scenario
from planner.world import World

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


@pytest.mark.parametrize(
    "field, value", [("map_residual", -0.1), ("map_cone", float("nan")), ("map_cone", 2.0)]
)
def test_stop_thresholds_validated(field, value):
    with pytest.raises(ConfigError, match=field):
        StopConfig(**{field: value})


def test_map_rule_stops_when_everything_is_sensed():
    scn = tiny_scenario()
    cfg = tiny_config(stop={"rule": "map"})
    world = World(scn, cfg)
    vq = cfg.map.lattice_mm**3
    ref = prior_stop_measures(world.incidence, vq)
    ep = _Episode(world, cfg, 0)
    # Nothing sensed: both measures at their prior value, the rule says go on.
    resid, cone = map_stop_measures(world.incidence, ep.occ, ep.observed, vq)
    assert resid / ref[0] == pytest.approx(1.0) and cone / ref[1] >= 1.0  # best ≥ mean cone
    assert not cfg.stop.map_says_done(resid / ref[0], cone / ref[1])
    # Every lattice point sensed (and absorbed by the map): nothing left, stop.
    everything = np.arange(len(world.query_points_mm))
    ep.observed[:] = True
    ep.pending.append(everything)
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
    planner = Boustrophedon()
    from planner.methods import PlanContext

    ctx = PlanContext(
        world=world, config=cfg, g=np.zeros(world.graph.n), detected=np.zeros(0, bool)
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
