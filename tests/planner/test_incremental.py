"""The episode's incremental evaluation equals a full recomputation.

After a local map update only the points whose features reach a changed hinge are
predicted again, EI only where it can change and ``g`` only for vertices that see a
changed point; the map-stop measures are kept up to date from the changed points. Each
must agree with recomputing everything from the map as it stands.
"""

from __future__ import annotations

import numpy as np
import pytest

from anatomap.planner.episode.loop import open_episode
from anatomap.planner.mapping.acquisition import expected_improvement, vertex_values
from anatomap.planner.mapping.information import calibrate
from anatomap.planner.sensing.world import build_world
from anatomap.planner.stopping import map_stop_measures
from anatomap.planner.testing import (
    reference_cone_points,
    reference_features,
    tiny_config,
    tiny_scenario,
)


@pytest.mark.parametrize(
    ("method", "evidence", "sensor", "prior_mean"),
    [
        ("ours", "per-point", {}, 0.0),
        ("gain-rate", "per-point", {}, 0.0),
        ("ours", "per-look", {}, 0.0),
        ("gain-rate", "per-mm", {"miss_rate_deep": 0.3, "false_positive_rate": 0.02}, 0.0),
        ("gain-lesion", "per-point", {}, 0.0),  # a map with its own prior (map_prior_mean)
        ("ours", "per-point", {}, -1.0),  # the run's map prior, EI against it
    ],
)
def test_incremental_map_view_is_exact(
    method: str, evidence: str, sensor: dict, prior_mean: float
) -> None:
    scn = tiny_scenario()
    cfg = tiny_config(
        stop={"rule": "map", "max_iterations": 12},
        map={"evidence": evidence, "prior_mean": prior_mean},
        sensor=sensor,
        planner={"ei_occupancy": "against-prior" if prior_mean else "posterior"},
    )
    world = build_world(scn, cfg)
    ep = open_episode(world, method, cfg, 0, seed=1)
    steps = 0
    while not ep.done and steps < 12:
        ep.step()
        steps += 1
        p, std = ep.map.predict(world.phi, world.phi_sq)
        np.testing.assert_array_equal(ep.occ, p)
        np.testing.assert_array_equal(ep.std, std)
        # EI scores the map's odds against its prior (½ where nothing is known).
        against = cfg.planner.ei_occupancy == "against-prior" and ep.map_prior is not None
        q = calibrate(p, 0.5, ep.map_prior) if against else p
        ei = expected_improvement(q, std, float(q.max()), cfg.planner.xi)
        ei[ep.ei_known] = 0.0  # noiseless per-point evidence: sensed points are known
        assert ep.ei_known.any() == (evidence == "per-point")
        np.testing.assert_array_equal(ep.ei, ei)
        np.testing.assert_array_equal(ep.g, vertex_values(world.incidence, ei))
        # The stop measures read the map's odds against its own prior (½ by default).
        occ = ep.occ if ep.map_prior is None else calibrate(ep.occ, 0.5, ep.map_prior)
        assert (ep.map_prior is None) == (method != "gain-lesion" and prior_mean == 0.0)
        resid, cone = map_stop_measures(world.incidence, occ, ep.observed, 1.0)
        r2, c2 = ep.stop_measures()
        vq = cfg.map.lattice_mm**3
        assert r2 == pytest.approx(resid * vq, rel=1e-9)
        assert c2 == pytest.approx(cone * vq, rel=1e-9)
    assert steps >= 3


def test_edge_sensing_matches_direct_sensing() -> None:
    """The edge cache senses exactly what the sensor senses at the same poses."""
    scn = tiny_scenario()
    cfg = tiny_config()
    world = build_world(scn, cfg)
    rng = np.random.default_rng(3)
    nothing = np.zeros(len(world.tumor_points_mm), dtype=bool)
    for e in rng.choice(len(world.edges), size=min(25, len(world.edges)), replace=False):
        lo, hi = (int(x) for x in world.edges[e])
        for u, v in ((lo, hi), (hi, lo)):
            n = 3
            res, apexes = world.sense_edge(u, v, n, nothing)
            a, b = world.positions_mm[u], world.positions_mm[v]
            t = np.arange(1, n + 1) / n
            np.testing.assert_array_equal(apexes, a + t[:, None] * (b - a))
            axes = (1 - t)[:, None] * world.normals[u] + t[:, None] * world.normals[v]
            axes /= np.linalg.norm(axes, axis=1, keepdims=True)
            undetected = np.flatnonzero(world.tumor_reachable)
            direct = world.sense(apexes, axes, undetected)
            np.testing.assert_array_equal(res.observed, direct.observed)
            for got, want in zip(res.tumor_hits, direct.tumor_hits, strict=True):
                np.testing.assert_array_equal(got, want)


def test_compiled_cone_points_match_numpy() -> None:
    scn = tiny_scenario()
    world = build_world(scn, tiny_config())
    rng = np.random.default_rng(5)
    k = rng.choice(world.graph.n, size=40, replace=False)
    apexes = world.positions_mm[k] + rng.normal(0, 1.5, (40, 3))
    axes = world.normals[k] + rng.normal(0, 0.2, (40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    got = world.lattice.cone_points(world.cone, apexes, axes)
    want = reference_cone_points(world.lattice, world.cone, apexes, axes)
    assert len(got[1]) > 0
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


def test_compiled_astar_matches_python() -> None:
    from anatomap.planner.search import _astar_python, astar

    scn = tiny_scenario()
    world = build_world(scn, tiny_config())
    rng = np.random.default_rng(9)
    g = world.graph
    for _ in range(30):
        s, t = (int(x) for x in rng.choice(g.n, size=2, replace=False))
        w = world.edge_lengths_mm * (1 + rng.random(len(world.edges)) * 3)
        h = np.linalg.norm(world.positions_mm - world.positions_mm[t], axis=1)
        assert astar(g, s, t, w, h) == _astar_python(g, s, t, w, h)
        # Integer-valued weights make ties: the tie-breaking must match too.
        wi = np.ones(len(world.edges))
        assert astar(g, s, t, wi, None) == _astar_python(g, s, t, wi, None)


def test_compiled_features_match_numpy() -> None:
    from anatomap.planner.mapping.hilbert_map import HilbertMap

    scn = tiny_scenario()
    cfg = tiny_config()
    m = HilbertMap(scn.anatomy.box_min_mm, scn.anatomy.box_max_mm, cfg.map)
    rng = np.random.default_rng(2)
    lo, hi = scn.anatomy.box_min_mm, scn.anatomy.box_max_mm
    pts = lo + rng.random((500, 3)) * (hi - lo)
    pts[:5] = lo  # corners and faces of the box
    pts[5:10] = hi
    a, b = m.features(pts), reference_features(m, pts)
    for x, y in ((a.indptr, b.indptr), (a.indices, b.indices), (a.data, b.data)):
        np.testing.assert_array_equal(x, y)
