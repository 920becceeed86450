"""Speed of one replanning iteration at paper scale (3468 hinges, 3600 vertices).

Runs ``ours`` episodes on synthetic layouts and reports the median iteration and its
breakdown (map update, EI, vertex values, search), plus sensing (the simulated probe)
and the one-off world build. The last line is JSON with ``median_iteration_ms``.

    python benchmarks/planner_benchmark.py [--layouts 2] [--starts 3] [--method ours]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.episode import run_episode, start_vertex_for
from anatomap.planner.scenario.synthetic import make_synthetic
from anatomap.planner.sensing.world import build_world


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--layouts", type=int, default=2)
    ap.add_argument("--starts", type=int, default=3)
    ap.add_argument("--method", default="ours")
    args = ap.parse_args()
    cfg = EpisodeConfig()
    parts = ("map_update_ms", "ei_ms", "vertex_values_ms", "search_ms", "sensing_ms")
    rows: dict[str, list[float]] = {k: [] for k in (*parts, "iteration_ms")}
    builds, episodes = [], []
    for layout in range(args.layouts):
        scn = make_synthetic(layout)
        t0 = time.perf_counter()
        world = build_world(scn, cfg)
        world.eval_phi  # noqa: B018 - build the evaluation features outside the timing
        builds.append((time.perf_counter() - t0) * 1e3)
        for j in range(args.starts):
            start = start_vertex_for(scn, 1000 * layout + j)
            t0 = time.perf_counter()
            res = run_episode(scn, args.method, config=cfg, start_vertex=start, world=world)
            episodes.append((time.perf_counter() - t0) * 1e3)
            for r in res.records:
                for k in parts:
                    rows[k].append(getattr(r, k))
                rows["iteration_ms"].append(
                    r.map_update_ms + r.ei_ms + r.vertex_values_ms + r.search_ms
                )
    hinges = int(np.prod(cfg.map.hinges))
    out = {
        "method": args.method,
        "hinges": hinges,
        "vertices": int(scn.workspace.n_vertices),
        "query_points": len(world.query_points_mm),
        "iterations": len(rows["iteration_ms"]),
        "median_iteration_ms": float(np.median(rows["iteration_ms"])),
        "breakdown_median_ms": {k: float(np.median(rows[k])) for k in parts},
        "p90_iteration_ms": float(np.percentile(rows["iteration_ms"], 90)),
        "world_build_ms": float(np.median(builds)),
        "median_episode_ms": float(np.median(episodes)),
    }
    print(f"{out['iterations']} iterations at {hinges} hinges / {out['vertices']} vertices:")
    print(
        f"  median iteration {out['median_iteration_ms']:.1f} ms (map+EI+g+search), "
        f"p90 {out['p90_iteration_ms']:.1f} ms"
    )
    for k, v in out["breakdown_median_ms"].items():
        print(f"  {k:18s} {v:7.1f}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
