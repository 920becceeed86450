"""Session step latency: observation → next segment, at paper scale, through a real server.

A server (``anatomap serve``, 127.0.0.1) on a store holding a paper-scale synthetic
layout; N concurrent sessions, each driven like ``anatomap robot-sim``: the client senses
every pose of the segment against the truth (client side, not timed) and posts the points
with their labels. Per observation it records

- ``server_ms``: the ``Server-Timing: app;dur`` of the answer (request in → answer out,
  the wait for the session process included);
- ``process_ms``: the session process's own time (``X-Session-Process-Ms``), and its
  parts (``X-Session-Timing``): ``parse`` (the body parsed and validated), ``check``
  (checks against the session, points snapped onto the lattice), ``step`` (what was
  sensed absorbed into the episode, or simulated), ``plan`` (the planner's next
  iteration: map update, EI, stop measures, search), ``answer`` (its JSON and hash),
  ``log`` (the observation log line, on disk before the answer leaves);
- ``server``: ``server_ms − process_ms``, the server's own share (reading the body,
  the hop to the session process and back);
- ``client_ms``: the client's round trip (serialising the body, HTTP, parsing the answer).

``--mode points`` (the default; ``reported`` is the old name) posts world points with
their labels, as a robot reports them; ``--mode ids`` the sensed points' query-lattice
ids (a body about 3.5× smaller); ``--mode simulate`` posts ``simulate: true`` (no points
in the body: the step alone). ``--rounds R`` drives R sessions one after another per
concurrency level (more samples for the p99). Prints p50/p99 per run with the load
average beside them, and a JSON last line.

    python benchmarks/session_latency.py --sessions 1 10 --steps 60 --layout 5
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from anatomap.client import AnatomapClient, reading
from anatomap.planner.config import EpisodeConfig
from anatomap.planner.scenario import save_scenario
from anatomap.planner.scenario.synthetic import make_synthetic
from anatomap.planner.sensing.world import build_world
from anatomap.service.testing import Server


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _sensor(scenario: Any, config: EpisodeConfig, ids_only: bool) -> Any:
    world = build_world(scenario, config)

    def sense(apexes: Any, axes: Any) -> list[dict[str, Any]]:
        apexes = np.asarray(apexes, dtype=np.float64).reshape(-1, 3)
        axes = np.asarray(axes, dtype=np.float64).reshape(-1, 3)
        pose, ids = world.lattice.cone_points(world.cone, apexes, axes)
        bounds = np.searchsorted(pose, np.arange(len(apexes) + 1))
        out = []
        for k in range(len(apexes)):
            got = ids[bounds[k] : bounds[k + 1]]
            labels = world.query_labels[got].tolist()
            if ids_only:
                out.append(reading(lattice_ids=got.tolist(), labels=labels))
            else:
                out.append(reading(world.query_points_mm[got].tolist(), labels))
        return out

    return world, sense


def _drive(
    url: str,
    scenario: Any,
    method: str,
    start: int,
    steps: int,
    mode: str,
    sense: Any,
    world: Any,
    out: list[dict[str, float]],
    barrier: threading.Barrier,
) -> None:
    with AnatomapClient(url, timeout_s=300) as api:
        first = sense(world.positions_mm[start], world.normals[start])[0]
        session = api.create_session(
            scenario.id, method=method, start_vertex=start, start_reading=first
        )
        barrier.wait()
        for _ in range(steps):
            if session.done:
                break
            seg = session.segment
            poses = [] if mode == "simulate" else sense(seg.positions_mm, seg.axes)
            t0 = time.perf_counter()
            if mode == "simulate":
                session.simulate()
            else:
                session.observe(poses)
            client_ms = (time.perf_counter() - t0) * 1e3
            resp_ms = api.last_server_ms or float("nan")
            out.append(
                {
                    "client_ms": client_ms,
                    "server_ms": resp_ms,
                    "process_ms": api.last_process_ms or float("nan"),
                    **{f"{k}_ms": v for k, v in api.last_parts_ms.items()},
                    "points": float(
                        sum(len(p.get("points_mm") or p.get("lattice_ids") or ()) for p in poses)
                    ),
                }
            )


#: The session process's parts of an observation (``X-Session-Timing``).
_PARTS = ("parse", "check", "step", "plan", "answer", "log")


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sessions", type=int, nargs="+", default=[1, 10])
    p.add_argument("--steps", type=int, default=30, help="observations per session")
    p.add_argument("--method", default="ours")
    p.add_argument("--mode", choices=["points", "reported", "ids", "simulate"], default="points")
    p.add_argument("--rounds", type=int, default=1, help="sessions in turn per level")
    p.add_argument("--layout", type=int, default=0)
    p.add_argument("--processes", type=int, default=1, help="ANATOMAP_SESSION_PROCESSES")
    args = p.parse_args(argv)
    if args.mode == "reported":
        args.mode = "points"

    config = EpisodeConfig()
    scenario = make_synthetic(args.layout, seed=0)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        save_scenario(scenario, data / "scenarios")
        world, sense = _sensor(scenario, config, args.mode == "ids")
        server = Server(
            data,
            ANATOMAP_WORKERS="1",
            ANATOMAP_SESSION_MAX_LIVE="16",
            ANATOMAP_SESSION_PROCESSES=str(args.processes),
            ANATOMAP_MAX_BODY_BYTES=str(16 * 1024 * 1024),
        ).start()
        try:
            # one warm-up session (world build, numba's cached code)
            warm: list[dict[str, float]] = []
            _drive(
                server.url,
                scenario,
                args.method,
                0,
                2,
                args.mode,
                sense,
                world,
                warm,
                threading.Barrier(1),
            )
            rng = np.random.default_rng(7)
            for n in args.sessions:
                samples: list[list[dict[str, float]]] = [[] for _ in range(n * args.rounds)]
                load_before = _load()
                t0 = time.perf_counter()
                for r in range(args.rounds):
                    starts = rng.integers(world.graph.n, size=n)
                    barrier = threading.Barrier(n)
                    threads = [
                        threading.Thread(
                            target=_drive,
                            args=(
                                server.url,
                                scenario,
                                args.method,
                                int(starts[i]),
                                args.steps,
                                args.mode,
                                sense,
                                world,
                                samples[r * n + i],
                                barrier,
                            ),
                        )
                        for i in range(n)
                    ]
                    for t in threads:
                        t.start()
                    for t in threads:
                        t.join()
                wall = time.perf_counter() - t0
                flat = [s for per in samples for s in per]
                for s in flat:
                    s["server_own_ms"] = s["server_ms"] - s["process_ms"]
                run: dict[str, Any] = {
                    "sessions": n,
                    "rounds": args.rounds,
                    "observations": len(flat),
                    **{
                        f"{key}_ms_p{q}": _pct([s.get(f"{key}_ms", np.nan) for s in flat], q)
                        for key in ("server", "process", *_PARTS, "server_own", "client")
                        for q in (50, 99)
                    },
                    "points_per_observation": _pct([s["points"] for s in flat], 50),
                    "wall_s": wall,
                    "load_before": load_before,
                    "load_after": _load(),
                }
                runs.append(run)
                parts = ", ".join(
                    f"{k} {run[f'{k}_ms_p50']:.1f}/{run[f'{k}_ms_p99']:.1f}"
                    for k in (*_PARTS, "server_own")
                )
                print(
                    f"{n:3d} session(s) x {args.rounds}, {len(flat)} observations ({args.mode}, "
                    f"{run['points_per_observation']:.0f} points each): server p50 "
                    f"{run['server_ms_p50']:.1f} ms p99 {run['server_ms_p99']:.1f} ms "
                    f"[p50/p99: {parts}]; client p50 {run['client_ms_p50']:.1f} ms p99 "
                    f"{run['client_ms_p99']:.1f} ms; load {load_before} -> {run['load_after']}",
                    flush=True,
                )
        finally:
            server.stop()
    doc = {
        "benchmark": "session_latency",
        "method": args.method,
        "mode": args.mode,
        "session_processes": args.processes,
        "scenario": scenario.id,
        "vertices": int(world.graph.n),
        "lattice_points": len(world.query_points_mm),
        "cpus": os.cpu_count(),
        "runs": runs,
    }
    print(json.dumps(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
