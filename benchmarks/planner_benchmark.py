"""Speed of one planning iteration at paper scale (3468 hinges, 3600 vertices).

Runs episodes on synthetic layouts and reports, per method, the median iteration: all
the loop does per iteration — map update, prediction and EI, vertex values, the stop
and hideable measures, and the planner's search — and, apart, the simulated sensing
per iteration, plus the one-off world build. ``--compare`` also runs the same trials
under other config presets in the same process (ratios on a shared, noisy machine mean
more than absolute times). The last line is JSON with ``median_iteration_ms`` and
``sensing_ms`` (of the first method, default config) and the machine's load average.

    python benchmarks/planner_benchmark.py [--layouts 2] [--starts 3] [--methods ours]
        [--compare paper]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from anatomap.planner.config import EpisodeConfig, preset
from anatomap.planner.episode import run_episode, start_vertex_for
from anatomap.planner.scenario.synthetic import make_synthetic
from anatomap.planner.sensing.world import build_world

PARTS = ("map_update_ms", "ei_ms", "vertex_values_ms", "stop_ms", "search_ms")


def measure(method: str, cfg: EpisodeConfig, layouts: int, starts: int) -> dict[str, object]:
    rows: dict[str, list[float]] = {k: [] for k in (*PARTS, "sensing_ms", "iteration_ms")}
    builds, episodes = [], []
    for layout in range(layouts):
        scn = make_synthetic(layout, seed=7)  # development seed, not the benchmark's
        t0 = time.perf_counter()
        world = build_world(scn, cfg)
        world.eval_phi  # noqa: B018 - build the evaluation features outside the timing
        builds.append((time.perf_counter() - t0) * 1e3)
        for j in range(starts):
            start = start_vertex_for(scn, 1000 * layout + j)
            t0 = time.perf_counter()
            res = run_episode(scn, method, config=cfg, start_vertex=start, world=world)
            episodes.append((time.perf_counter() - t0) * 1e3)
            for r in res.records:
                for k in (*PARTS, "sensing_ms"):
                    rows[k].append(getattr(r, k))
                rows["iteration_ms"].append(sum(getattr(r, k) for k in PARTS))
    return {
        "method": method,
        "iterations": len(rows["iteration_ms"]),
        "median_iteration_ms": float(np.median(rows["iteration_ms"])),
        "p90_iteration_ms": float(np.percentile(rows["iteration_ms"], 90)),
        "sensing_ms": float(np.median(rows["sensing_ms"])),
        "breakdown_median_ms": {k: float(np.median(rows[k])) for k in PARTS},
        "world_build_ms": float(np.median(builds)),
        "median_episode_ms": float(np.median(episodes)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--layouts", type=int, default=2)
    ap.add_argument("--starts", type=int, default=3)
    ap.add_argument("--methods", default="ours", help="comma-separated methods")
    ap.add_argument(
        "--compare", default="", help="comma-separated config presets to run as well (paper)"
    )
    args = ap.parse_args()
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)  # as in evaluation workers
    configs = {"default": EpisodeConfig()}
    for name in filter(None, args.compare.split(",")):
        configs[name] = preset(name)
    results = []
    for cfg_name, cfg in configs.items():
        for method in args.methods.split(","):
            r = measure(method, cfg, args.layouts, args.starts)
            r["config"] = cfg_name
            results.append(r)
            print(
                f"{method:16s} [{cfg_name}] {r['iterations']:4d} iterations: median "
                f"{r['median_iteration_ms']:.1f} ms (p90 {r['p90_iteration_ms']:.1f}), "
                f"sensing {r['sensing_ms']:.1f} ms/iteration, world build "
                f"{r['world_build_ms']:.0f} ms"
            )
            for k, v in r["breakdown_median_ms"].items():  # type: ignore[union-attr]
                print(f"    {k:18s} {v:7.2f}")
    first = results[0]
    out = {
        "median_iteration_ms": first["median_iteration_ms"],
        "sensing_ms": first["sensing_ms"],
        "method": first["method"],
        "hinges": int(np.prod(EpisodeConfig().map.hinges)),
        "load_average": list(os.getloadavg()),
        "results": results,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
