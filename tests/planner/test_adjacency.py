"""Every method moves on the surface: consecutive path vertices are workspace neighbours.

A path that jumps between vertices that are not neighbours cuts across holes and
dropped cliffs that the other methods must walk around (issue 10: ``straight-line``
did, 70 jumps in 9 demo trials).
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from anatomap.planner.config import METHODS
from anatomap.planner.episode import run_episode
from anatomap.planner.scenario import Scenario, Workspace
from anatomap.planner.search import straight_line
from anatomap.planner.sensing.world import build_world
from anatomap.planner.testing import tiny_config, tiny_scenario


def holed_scenario() -> Scenario:
    """The tiny scenario with a hole of 12 mm radius punched through its workspace (as
    a segmentation gap or a dropped cliff leaves one)."""
    scn = tiny_scenario(layout=1)
    ws = scn.workspace
    centre = ws.positions_mm.mean(axis=0)
    span = np.ptp(ws.positions_mm, axis=0)
    plane = np.argsort(span)[1:]  # the surface's two long axes
    d = np.linalg.norm((ws.positions_mm - centre)[:, plane], axis=1)
    keep = np.flatnonzero(d > 12.0)
    remap = np.full(len(ws.positions_mm), -1)
    remap[keep] = np.arange(len(keep))
    ok = (remap[ws.edges[:, 0]] >= 0) & (remap[ws.edges[:, 1]] >= 0)
    holed = Workspace(
        positions_mm=ws.positions_mm[keep],
        normals=ws.normals[keep],
        edges=remap[ws.edges[ok]],
        edge_lengths_mm=ws.edge_lengths_mm[ok],
        grid_ij=ws.grid_ij[keep],
    )
    return dataclasses.replace(scn, id="tiny-holed", workspace=holed)


def _edges(world) -> set[tuple[int, int]]:
    return {(int(a), int(b)) for a, b in world.edges} | {(int(b), int(a)) for a, b in world.edges}


@pytest.mark.parametrize("method", METHODS)
def test_consecutive_path_vertices_are_neighbours(method: str) -> None:
    scn = holed_scenario()
    cfg = tiny_config(stop={"max_iterations": 25})
    world = build_world(scn, cfg)
    edges = _edges(world)
    for start in (0, 300):
        res = run_episode(scn, method, config=cfg, start_vertex=start, world=world)
        assert len(res.path) > 1
        jumps = [(u, v) for u, v in itertools.pairwise(res.path) if (u, v) not in edges]
        assert not jumps, f"{method} jumped between non-neighbours: {jumps[:5]}"


def test_straight_line_chord_is_walked_on_the_surface() -> None:
    scn = holed_scenario()
    world = build_world(scn, tiny_config())
    edges = _edges(world)
    g = world.graph
    assert g.component.max() == 0  # a hole, not a cut
    # Across the hole: the two ends of the row of vertices through its centre.
    pos = world.positions_mm
    centre = pos.mean(axis=0)
    along, across = np.argsort(np.ptp(pos, axis=0))[:0:-1]
    row = np.flatnonzero(np.abs(pos[:, across] - centre[across]) < 2.0)
    src = int(row[np.argmin(pos[row, along])])
    dst = int(row[np.argmax(pos[row, along])])
    chord = straight_line(world.positions_mm, src, dst, tree=world.vertex_tree)
    assert any((u, v) not in edges for u, v in itertools.pairwise(chord))  # the bare chord jumps
    walked = straight_line(
        world.positions_mm,
        src,
        dst,
        tree=world.vertex_tree,
        graph=g,
        lengths_mm=world.edge_lengths_mm,
    )
    assert walked[0] == src and walked[-1] == dst
    assert all((u, v) in edges for u, v in itertools.pairwise(walked))


def test_top_k_is_the_stable_argsort_prefix():
    from anatomap.planner.planning.base import top_k

    rng = np.random.default_rng(3)
    for n in (1, 5, 40, 3600):
        for k in (0, 1, 3, 24, n, n + 2):
            # Coarse values make ties common, including at the k-th place.
            score = rng.integers(-2, 6, size=n).astype(np.float64) / 3
            score[rng.random(n) < 0.2] = -1.0
            expected = np.argsort(-score, kind="stable")[:k]
            np.testing.assert_array_equal(top_k(score, k), expected)


@pytest.mark.parametrize("limits", [None, (5.0, 10.0, 20.0)])
def test_gain_per_distance_with_top_keeps_the_whole_search_best(monkeypatch, limits):
    # With top=k the search stops at a radius once nothing beyond can enter the k best:
    # those k (and their order, ties included) and their paths are the whole search's.
    # Small radii make most searches retry, and some fall back to the whole graph.
    from anatomap.planner.planning import base
    from anatomap.planner.planning.base import gain_per_distance, top_k, unwind

    if limits is not None:
        monkeypatch.setattr(base, "_SEARCH_LIMITS_MM", limits)

    world = build_world(tiny_scenario(layout=1), tiny_config()).geometry
    n = world.graph.n
    rng = np.random.default_rng(5)
    far = np.argsort(np.linalg.norm(world.positions_mm - world.positions_mm[0], axis=1))
    cases = [rng.integers(0, 4, size=n).astype(np.float64) for _ in range(6)]
    cases.append(np.where(np.isin(np.arange(n), far[-5:]), 1.0, 0.0))  # only far gain
    cases.append(np.zeros(n))  # none at all
    for gain in cases:
        for current in (0, int(far[len(far) // 2]), int(far[-1])):
            for k in (1, 8, 24):
                full, pred_full = gain_per_distance(world, gain, current, 10.0)
                fast, pred_fast = gain_per_distance(world, gain, current, 10.0, top=k)
                best = top_k(full, k)
                best = best[full[best] > 0]
                got = top_k(fast, k)
                got = got[fast[got] > 0]
                np.testing.assert_array_equal(got, best)
                np.testing.assert_array_equal(fast[got], full[best])
                for v in got.tolist():
                    assert unwind(pred_fast, current, v) == unwind(pred_full, current, v)
