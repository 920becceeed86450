"""``anatomap robot-sim``: a simulated probe that drives a live server through the session
API only.

The probe senses on the client side, against the scenario's truth read from the local
store (the same store the server uses, or a copy of it): at every pose of the segment the
server sends, it takes the query-lattice points inside the sensor cone and their true
labels, and reports them as world points with labels (``POST /sessions/{id}/
observations``), as a robot would report what its probe saw. Nothing but the REST API
connects it to the planner, and it writes the session's trial record (the
``results.json`` trial format) to ``--out``. For the same scenario, method, config, start
vertex and seed it gives the path and arc length of ``anatomap evaluate``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from anatomap.cli.commands._common import add_config_args, config_from_args
from anatomap.cli.commands.scenarios import add_store_argument, default_store

__all__ = ["register", "run", "simulate_robot"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "robot-sim",
        help="drive a live server's planning session with a simulated probe",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--server", required=True, metavar="URL", help="e.g. http://127.0.0.1:8000")
    p.add_argument("--token", default=None, help="bearer token (when the server has tokens)")
    add_store_argument(p)
    p.add_argument("--scenario", required=True, metavar="ID", help="stored scenario id")
    p.add_argument("--method", default="ours", help="planning method (default ours)")
    p.add_argument("--start-vertex", type=int, required=True, metavar="V", help="first pose")
    p.add_argument("--seed", type=int, default=0, help="the trial's seed (default 0)")
    p.add_argument(
        "--start-index", type=int, default=0, help="start_index of the trial record (default 0)"
    )
    p.add_argument("--out", required=True, metavar="FILE", help="trial record (JSON)")
    p.add_argument("--retries", type=int, default=8, help="retries of a failed request")
    p.add_argument(
        "--lattice-ids",
        action="store_true",
        help="report sensed points by their query-lattice ids (4× smaller bodies; a long "
        "segment's world points can exceed the server's ANATOMAP_MAX_BODY_BYTES)",
    )
    add_config_args(p)
    p.set_defaults(func=run)


def simulate_robot(
    api: Any,
    scenario: Any,
    config: Any,
    *,
    method: str,
    start_vertex: int,
    seed: int,
    on_step: Any = None,
    ids_only: bool = False,
) -> tuple[Any, dict[str, float]]:
    """Run one session to its end, sensing client-side against ``scenario``'s truth;
    returns the session and client-side figures. ``ids_only``: report the sensed points
    by their query-lattice ids (a body about 4× smaller) instead of world points."""
    import numpy as np

    from anatomap.client import reading
    from anatomap.planner.sensing.world import build_world

    world = build_world(scenario, config)
    lattice, cone = world.lattice, world.cone
    index = {tuple(q): i for i, q in enumerate(world.query_points_mm.tolist())} if ids_only else {}

    def sense(apexes: Any, axes: Any) -> list[dict[str, Any]]:
        apexes = np.asarray(apexes, dtype=np.float64).reshape(-1, 3)
        axes = np.asarray(axes, dtype=np.float64).reshape(-1, 3)
        pose, ids = lattice.cone_points(cone, apexes, axes)
        bounds = np.searchsorted(pose, np.arange(len(apexes) + 1))
        out = []
        for k in range(len(apexes)):
            got = ids[bounds[k] : bounds[k + 1]]
            out.append(
                reading(world.query_points_mm[got].tolist(), world.query_labels[got].tolist())
            )
        return out

    start = sense(world.positions_mm[start_vertex], world.normals[start_vertex])[0]
    session = api.create_session(
        scenario.id,
        method=method,
        seed=seed,
        start_vertex=start_vertex,
        start_reading=start,
        config=json.loads(json.dumps(config.to_dict())),
    )
    steps, client_ms, biggest = 0, 0.0, 0
    while not session.done:
        seg = session.segment
        poses = sense(seg.positions_mm, seg.axes)
        if ids_only:
            poses = [
                {"lattice_ids": [index[tuple(q)] for q in p["points_mm"]], "labels": p["labels"]}
                for p in poses
            ]
        biggest = max(biggest, len(json.dumps(poses)))
        t0 = time.perf_counter()
        session.observe(poses)
        client_ms += (time.perf_counter() - t0) * 1e3
        steps += 1
        if on_step is not None:
            on_step(session)
    return session, {"steps": steps, "client_ms": client_ms, "max_body_bytes": biggest}


def run(args: argparse.Namespace) -> int:
    from anatomap.client import AnatomapClient
    from anatomap.planner.scenario import load_scenario, scenario_dir
    from anatomap.planner.storage import atomic_write_json

    config = config_from_args(args)
    store = args.store or default_store()
    scenario = load_scenario(scenario_dir(store, args.scenario))
    with AnatomapClient(args.server, token=args.token, retries=args.retries) as api:
        session, figures = simulate_robot(
            api,
            scenario,
            config,
            method=args.method,
            start_vertex=args.start_vertex,
            seed=args.seed,
            ids_only=args.lattice_ids,
        )
        record = session.result()
    record["start_index"] = args.start_index
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, record, indent=1)
    print(
        f"robot-sim: {args.method} on {args.scenario} from vertex {args.start_vertex}: "
        f"{figures['steps']} observations, stop {record['stop_reason']}, arc length "
        f"{record['arc_length_mm']:.1f} mm, detection {record['detection_fraction']:.3f}, "
        f"AUPRC {record['auprc']:.3f}; mean round trip "
        f"{figures['client_ms'] / max(1, figures['steps']):.1f} ms; session {session.id} -> {out}"
    )
    return 0
