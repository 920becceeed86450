"""The episode's incremental evaluation equals a full recomputation.

After a local map update only the points whose features reach a changed hinge are
predicted again, EI only where it can change and ``g`` only for vertices that see a
changed point; the map-stop measures are kept up to date from the changed points. Each
must agree with recomputing everything from the map as it stands.
"""

from __future__ import annotations

import numpy as np
import pytest

from anatomap.planner.episode.loop import Episode
from anatomap.planner.mapping.acquisition import expected_improvement, vertex_values
from anatomap.planner.planning import make_planner
from anatomap.planner.sensing.world import build_world
from anatomap.planner.stopping import map_stop_measures
from anatomap.planner.testing import tiny_config, tiny_scenario


@pytest.mark.parametrize("method", ["ours", "gain-rate"])
def test_incremental_map_view_is_exact(method: str) -> None:
    scn = tiny_scenario()
    cfg = tiny_config(stop={"rule": "map", "max_iterations": 12})
    world = build_world(scn, cfg)
    ep = Episode(world, cfg, make_planner(method, cfg), 0)
    ep.sense_start()
    steps = 0
    while not ep.done and steps < 12:
        ep.step()
        steps += 1
        p, std = ep.map.predict(world.phi, world.phi_sq)
        np.testing.assert_array_equal(ep.occ, p)
        np.testing.assert_array_equal(ep.std, std)
        ei = expected_improvement(p, std, float(p.max()), cfg.planner.xi)
        np.testing.assert_array_equal(ep.ei, ei)
        np.testing.assert_array_equal(ep.g, vertex_values(world.incidence, ei))
        resid, cone = map_stop_measures(world.incidence, ep.occ, ep.observed, 1.0)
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
