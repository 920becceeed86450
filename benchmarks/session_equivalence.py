"""``anatomap robot-sim`` through a real server against ``anatomap evaluate``, at paper scale.

3 synthetic layouts (seed 0, layouts 0-2) and 2 ingested LiTS-format phantoms (``anatomap
phantoms --count 2 --seed 2`` → ``anatomap ingest``) in one store; ``anatomap evaluate
--store`` over them with 2 starts per scenario and the methods given; then, for every
trial, the same scenario, method, start vertex and seed driven through the session API
by the simulated probe (``simulate_robot``, client-side sensing, as ``robot-sim`` does).
Checks per trial: the same path vertex for vertex, ``arc_length_mm`` within 1e-6
relative. Prints one line per trial and a JSON last line; exit 1 on a mismatch.

    python benchmarks/session_equivalence.py --methods ours,gain-lookahead
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

from anatomap.cli.commands.robot_sim import simulate_robot
from anatomap.cli.entrypoint import main as cli_main
from anatomap.client import AnatomapClient
from anatomap.planner.config import EpisodeConfig
from anatomap.planner.scenario import load_scenario, save_scenario, scenario_dir
from anatomap.planner.scenario.synthetic import make_synthetic
from anatomap.service.testing import Server


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--methods", default="ours,gain-lookahead")
    p.add_argument("--layouts", type=int, default=3)
    p.add_argument("--phantoms", type=int, default=2)
    p.add_argument("--starts", type=int, default=2)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument(
        "--work", default=None, help="keep the store and results here (reused when present)"
    )
    args = p.parse_args(argv)
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.work or tmp)
        data = work / "data"
        store = data / "scenarios"
        for layout in range(args.layouts):
            save_scenario(make_synthetic(layout, seed=0), store)
        if args.phantoms and not (work / "phantoms").is_dir():
            ph = work / "phantoms"
            cli_main(
                [
                    "phantoms",
                    "--out",
                    str(ph),
                    "--count",
                    str(args.phantoms),
                    "--seed",
                    "2",
                    "--shape",
                    "160,160,60",
                ]
            )
            cli_main(["ingest", str(ph), "--store", str(store), "--workers", "1", "--no-progress"])
        out = work / "eval"
        status = (
            0
            if (out / "results.json").is_file()
            else cli_main(
                [
                    "evaluate",
                    "--store",
                    str(store),
                    "--starts",
                    str(args.starts),
                    "--methods",
                    args.methods,
                    "--out",
                    str(out),
                    "--no-figures",
                    "--no-progress",
                    "--workers",
                    str(args.workers),
                ]
            )
        )
        if status:
            return status
        doc = json.loads((out / "results.json").read_text())
        config = EpisodeConfig.from_dict(doc["config"]["episode"])
        trials = doc["trials"]
        # a long segment reported as world points can exceed the default 1 MiB body
        server = Server(
            data, ANATOMAP_WORKERS="1", ANATOMAP_MAX_BODY_BYTES=str(16 * 1024 * 1024)
        ).start()
        rows, bad, biggest = [], 0, 0
        try:
            with AnatomapClient(server.url, timeout_s=600) as api:
                scenarios = {}
                for t in trials:
                    sid = t["scenario"]
                    if sid not in scenarios:
                        scenarios[sid] = load_scenario(scenario_dir(store, sid))
                    t0 = time.perf_counter()
                    session, figures = simulate_robot(
                        api,
                        scenarios[sid],
                        config,
                        method=t["method"],
                        start_vertex=t["start"],
                        seed=t["seed"],
                    )
                    got = session.result()
                    same_path = got["path"] == t["path"]
                    rel = abs(got["arc_length_mm"] - t["arc_length_mm"]) / max(
                        abs(t["arc_length_mm"]), 1e-12
                    )
                    ok = same_path and rel <= 1e-6 and math.isfinite(rel)
                    bad += not ok
                    row = {
                        "scenario": sid,
                        "method": t["method"],
                        "start": t["start"],
                        "seed": t["seed"],
                        "vertices": len(t["path"]),
                        "same_path": same_path,
                        "arc_length_mm": t["arc_length_mm"],
                        "robot_arc_length_mm": got["arc_length_mm"],
                        "rel_diff": rel,
                        "auprc_diff": got["auprc"] - t["auprc"],
                        "observations": figures["steps"],
                        "seconds": time.perf_counter() - t0,
                    }
                    rows.append(row)
                    print(
                        f"{'ok ' if ok else 'BAD'} {sid:>24} {t['method']:>15} start "
                        f"{t['start']:>5}: path {len(t['path'])} vertices "
                        f"{'identical' if same_path else 'DIFFERENT'}, arc "
                        f"{t['arc_length_mm']:.3f} vs {got['arc_length_mm']:.3f} mm "
                        f"(rel {rel:.1e}), {figures['steps']} observations",
                        flush=True,
                    )
                    session.delete()
                    biggest = max(biggest, figures.get("max_body_bytes", 0))
        finally:
            server.stop()
    summary = {
        "benchmark": "session_equivalence",
        "trials": len(rows),
        "mismatches": bad,
        "max_rel_diff": max((r["rel_diff"] for r in rows), default=0.0),
        "max_body_bytes": biggest,
        "seconds": time.perf_counter() - t_start,
        "load": " ".join(f"{x:.2f}" for x in os.getloadavg()),
        "rows": rows,
    }
    print(json.dumps(summary))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
