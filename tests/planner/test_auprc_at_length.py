"""benchmarks/auprc_at_length.py: the replay is the evaluation's episode up to its stop."""

from __future__ import annotations

import math

import numpy as np

from anatomap.planner.episode.loop import run_episode
from anatomap.planner.sensing.world import build_world
from anatomap.planner.testing import tiny_config, tiny_scenario


def test_replay_stops_where_the_episode_does_and_runs_on_past_it(load_benchmark) -> None:
    aal = load_benchmark("auprc_at_length")
    scn, cfg = tiny_scenario(), tiny_config()
    world = build_world(scn, cfg)
    for method in ("ours", "gain-lesion"):
        ref = run_episode(scn, method, config=cfg, start_vertex=0, seed=3, world=world)
        crossed, curve = aal._curve(world, method, cfg, 0, 3, 0.0)
        assert ref.reached and crossed is not None
        assert math.isclose(crossed, ref.arc_length_mm)  # the evaluation's stopping length
        # Driven on to twice that length: the same crossing, a longer curve.
        crossed2, longer = aal._curve(world, method, cfg, 0, 3, 2.0 * crossed)
        assert crossed2 == crossed and longer[: len(curve) - 1] == curve[:-1]
        arcs = [a for a, _ in longer]
        assert arcs == sorted(arcs) and arcs[-1] >= 2.0 * crossed
        assert all(0.0 <= au <= 1.0 for _, au in longer)
    # _at: the last record at or before the length.
    pts = [(0.0, 0.1), (10.0, 0.2), (20.0, 0.3)]
    assert aal._at(pts, 15.0) == 0.2 and aal._at(pts, 20.0) == 0.3
    assert math.isnan(aal._at(pts, -1.0))
    assert np.isfinite(aal._at(pts, 1e9))


def test_a_run_records_sources_that_describe_them_back() -> None:
    from anatomap.planner.evaluation.sweep import (
        StoredSource,
        SyntheticSource,
        _describe,
        source_from_description,
    )

    for src in (SyntheticSource(layout=3, seed=7), StoredSource("/some/store/lits-0-abc")):
        d = (
            _describe(src)
            if isinstance(src, SyntheticSource)
            else {"kind": "stored", "path": src.path, "id": "lits-0-abc"}
        )
        assert source_from_description(d) == src
