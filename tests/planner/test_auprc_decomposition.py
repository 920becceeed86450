"""benchmarks/auprc_decomposition.py: its map score is the evaluation's own, its sensed mask
follows the observed lattice, and its 2 × 2 scores are the documented ones."""

from __future__ import annotations

import math

import numpy as np

from anatomap.planner.episode.loop import open_episode, run_episode
from anatomap.planner.metrics import auprc
from anatomap.planner.sensing.world import build_world
from anatomap.planner.testing import tiny_config, tiny_scenario


def test_decomposition_scores_the_evaluations_map_and_the_readings(load_benchmark) -> None:
    mod = load_benchmark("auprc_decomposition")
    scn, cfg = tiny_scenario(), tiny_config()
    world = build_world(scn, cfg)
    for method in ("ours", "gain-lesion"):
        res = run_episode(scn, method, config=cfg, start_vertex=0, seed=4, world=world)
        got = mod.decompose(world, method, cfg, 0, 4)
        assert got["reached"] == res.reached
        assert math.isclose(got["length"], res.arc_length_mm)
        assert math.isclose(got["map"], res.auprc)  # the evaluation's own score
        labels = scn.anatomy.eval_labels
        occ = np.asarray(res.eval_occupancy)
        assert got["fp_unsensed"] + got["fp_sensed"] == int((~labels & (occ > 0.5)).sum())
        assert 0 <= got["fp_far"] <= got["fp_unsensed"] + got["fp_sensed"]
        assert math.isclose(got["tumor_below_half"], float((occ[labels] <= 0.5).mean()))
        # The 2 × 2 design: truth on the sensed points can only help a map that ranks
        # them anywhere but first, and ½ off them removes the map's inference there.
        sensed = mod.sensed_mask(world, ep_observed(world, method, cfg), cfg.map.lattice_mm)
        truth = labels.astype(float)
        assert math.isclose(got["exact_where_sensed"], auprc(labels, np.where(sensed, truth, occ)))
        assert math.isclose(got["coverage"], auprc(labels, np.where(sensed, truth, 0.5)))
        assert math.isclose(got["map_unsensed_half"], auprc(labels, np.where(sensed, occ, 0.5)))


def ep_observed(world, method, cfg):
    ep = open_episode(world, method, cfg, 0, seed=4)
    while not ep.done:
        ep.step()
    return ep.observed


def test_sensed_mask_follows_the_lattice_points_inside_sensed_cones(load_benchmark) -> None:
    mod = load_benchmark("auprc_decomposition")
    scn, cfg = tiny_scenario(), tiny_config()
    world = build_world(scn, cfg)
    ep = open_episode(world, "gain-lesion", cfg, 0, seed=4)
    for _ in range(4):
        ep.step()
    sensed = mod.sensed_mask(world, ep.observed, cfg.map.lattice_mm)
    assert sensed.any() and (~sensed).any()
    # Every sensed evaluation point is within half a lattice diagonal of an observed
    # lattice point, and the two lattices agree on how much of the organ was sensed.
    pts, q = scn.anatomy.eval_points_mm, world.query_points_mm
    obs = q[ep.observed]
    d = np.linalg.norm(pts[:, None, :] - obs[None, :, :], axis=2).min(axis=1)
    assert (d[sensed] <= 0.5 * np.sqrt(3) * cfg.map.lattice_mm + 1e-9).all()
    assert abs(sensed.mean() - ep.observed.mean()) < 0.05
