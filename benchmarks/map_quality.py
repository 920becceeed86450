"""Map quality vs. update rule and kernel width: AUPRC after a full raster scan.

For each setting, the probe senses every workspace vertex in raster order (chunked into
updates the size of a 6 cm replanning segment), then the map's AUPRC over the scenario's
evaluation points is measured. Prints a table and, on the last line, JSON.

    python benchmarks/map_quality.py [--layouts 3] [--factors 0.5 0.8 1.0 1.3]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from anatomap.planner.config import EpisodeConfig, MapConfig
from anatomap.planner.metrics import auprc
from anatomap.planner.scenario.synthetic import make_synthetic
from anatomap.planner.sensing.world import World


def full_scan_auprc(
    world: World, chunk_vertices: int = 24, per_tumor: list | None = None
) -> tuple[float, float, int]:
    m = world.new_map()
    observed = np.zeros(len(world.query_points_mm), dtype=bool)
    order = np.lexsort(
        (world.scenario.workspace.grid_ij[:, 1], world.scenario.workspace.grid_ij[:, 0])
    )
    t_update = 0.0
    updates = 0
    for s in range(0, len(order), chunk_vertices):
        rows = world.incidence[order[s : s + chunk_vertices]]
        idx = np.unique(rows.indices)
        new = idx[~observed[idx]]
        if not len(new):
            continue
        observed[new] = True
        t0 = time.perf_counter()
        m.update(world.phi[new], world.query_labels[new])
        t_update += time.perf_counter() - t0
        updates += 1
    p, _ = m.predict(world.eval_phi)
    if per_tumor is not None:
        for t in world.scenario.tumors:
            inside, _ = m.predict_points(t.points_mm)
            per_tumor.append((t.equivalent_diameter_mm, float(inside.mean())))
    return auprc(world.scenario.anatomy.eval_labels, p), 1e3 * t_update / max(updates, 1), updates


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--layouts", type=int, default=2)
    ap.add_argument("--factors", type=float, nargs="+", default=[0.5, 0.8, 1.0, 1.3])
    ap.add_argument("--updates", nargs="+", default=["coupled", "diagonal"])
    ap.add_argument("--truncate", type=float, default=2.0)
    ap.add_argument("--lattice", type=float, default=4.0)
    ap.add_argument("--prior", type=float, default=10.0)
    ap.add_argument("--em", type=int, default=2)
    args = ap.parse_args()
    scenarios = [make_synthetic(k) for k in range(args.layouts)]
    rows = []
    for update in args.updates:
        for f in args.factors:
            cfg = EpisodeConfig(
                map=MapConfig(
                    length_scale_factor=f,
                    update=update,
                    truncate=args.truncate,
                    lattice_mm=args.lattice,
                    prior_variance=args.prior,
                    em_iterations=args.em,
                )
            )
            scores, times, tumors = [], [], []
            for scn in scenarios:
                w = World(scn, cfg)
                a, t, _ = full_scan_auprc(w, per_tumor=tumors)
                scores.append(a)
                times.append(t)
            ell = World(scenarios[0], cfg).new_map().length_scale_mm
            by_size = {}
            for lo, hi in ((0, 15), (15, 22), (22, 60)):
                sel = [p for d, p in tumors if lo <= d < hi]
                by_size[f"{lo}-{hi}mm"] = round(float(np.mean(sel)), 3) if sel else None
            row = {
                "update": update,
                "length_scale_factor": f,
                "length_scale_mm": round(ell, 2),
                "auprc_mean": float(np.mean(scores)),
                "auprc": [round(s, 3) for s in scores],
                "update_ms": float(np.mean(times)),
                "mean_p_inside_tumor_by_diameter": by_size,
            }
            rows.append(row)
            print(
                f"{update:9s} f={f:4.2f} ell={ell:5.2f} mm  AUPRC {np.mean(scores):.3f} "
                f"{row['auprc']}  update {np.mean(times):6.1f} ms  "
                f"mean P inside tumors by diameter {by_size}",
                flush=True,
            )
    print(json.dumps({"rows": rows}))


if __name__ == "__main__":
    main()
