"""Load benchmark of the REST service (not a timed test).

Starts a real ``anatomap serve`` on 127.0.0.1 with a tiny scenario, then ``--clients``
concurrent clients submit ``--jobs`` sensing jobs between them and each follows its
jobs' Server-Sent Events to the end. A 429 (queue full) is the designed back-pressure:
the client waits ``Retry-After`` and resubmits; anything else is an error.

Reported: submit latency p50/p99 (accepted submissions, ms, as the client sees it and as
the server's ``Server-Timing`` says it spent), SSE lag p50/p99/max (ms,
receive time minus the event's write time ``t``, only for events written after the
client connected, so replays do not count), completion counts per final state, 429
count, other errors, wall time, the CPU seconds the benchmark's own clients, the server
process and its workers used during the run (the clients share the server's cores: read
the server time beside what they took), and the load averages at the start and end (the
machine may be shared: read latencies beside them). The last line of output is the JSON
summary.

    python benchmarks/load_benchmark.py [--clients 20] [--jobs 200] [--workers 2]

``--client-nice N`` lowers the priority of the clients (this process, after the server
has started at the default priority): an experiment that shows how much the clients,
which here share the server's two cores, cost its times. The figures in the README are
measured without it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import statistics
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anatomap.service.testing import TINY_CONFIG, Server, seed_store

QUICK = {**TINY_CONFIG, "stop": {"max_iterations": 3}}


_TICK = os.sysconf("SC_CLK_TCK")


def session_cpu_s(session: int) -> dict[str, float]:
    """CPU seconds (user + system) of the live processes in ``session`` (the server's
    session: the server itself and its pool workers), read from ``/proc``."""
    out = {"server": 0.0, "workers": 0.0}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        # after "pid (comm) ": state ppid pgrp session ... utime(12) stime(13)
        if int(fields[3]) != session:
            continue
        cpu = (int(fields[11]) + int(fields[12])) / _TICK
        out["server" if int(entry.name) == session else "workers"] += cpu
    return out


def pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


class Stats:
    def __init__(self) -> None:
        self.submit_ms: list[float] = []
        self.server_ms: list[float] = []
        self.lag_ms: list[float] = []
        self.final: Counter[str] = Counter()
        self.throttled = 0
        self.errors: list[str] = []


async def follow(client: httpx.AsyncClient, job_id: str, stats: Stats) -> None:
    opened = time.time()
    last_id: str | None = None
    for _ in range(5):  # resume with Last-Event-ID if the connection drops
        headers = {"Last-Event-ID": last_id} if last_id else {}
        try:
            async with client.stream("GET", f"/jobs/{job_id}/events", headers=headers) as r:
                if r.status_code != 200:
                    stats.errors.append(f"events {r.status_code}")
                    return
                async for line in r.aiter_lines():
                    if line.startswith("id:"):
                        last_id = line[3:].strip()
                    if not line.startswith("data:"):
                        continue
                    now = time.time()
                    event = json.loads(line[5:])
                    if event.get("t", 0) >= opened:
                        stats.lag_ms.append((now - event["t"]) * 1e3)
                    if event.get("type") == "state" and event.get("state") in (
                        "succeeded",
                        "failed",
                        "cancelled",
                    ):
                        stats.final[event["state"]] += 1
                        return
        except httpx.HTTPError as exc:
            stats.errors.append(f"events: {type(exc).__name__}")
    stats.errors.append(f"events for {job_id} never ended")


async def client_task(base: str, scenario: str, n_jobs: int, k: int, stats: Stats) -> None:
    timeout = httpx.Timeout(30.0, read=600.0)
    limits = httpx.Limits(max_connections=n_jobs + 2)
    async with httpx.AsyncClient(base_url=base, timeout=timeout, limits=limits) as client:
        followers = []
        for i in range(n_jobs):
            body = {"scenario_id": scenario, "method": "ours", "seed": k * 1000 + i, **QUICK}
            while True:
                t0 = time.perf_counter()
                try:
                    resp = await client.post("/jobs", json=body)
                except httpx.HTTPError as exc:
                    stats.errors.append(f"submit: {type(exc).__name__}")
                    break
                if resp.status_code == 202:
                    stats.submit_ms.append((time.perf_counter() - t0) * 1e3)
                    timing = resp.headers.get("server-timing", "")
                    if "dur=" in timing:
                        stats.server_ms.append(float(timing.split("dur=")[1]))
                    followers.append(asyncio.create_task(follow(client, resp.json()["id"], stats)))
                    break
                if resp.status_code == 429:
                    stats.throttled += 1
                    await asyncio.sleep(float(resp.headers.get("Retry-After", "1")))
                    continue
                stats.errors.append(f"submit {resp.status_code}: {resp.text[:200]}")
                break
        await asyncio.gather(*followers)


async def run(base: str, scenario: str, clients: int, jobs: int) -> tuple[Stats, float]:
    stats = Stats()
    per = [jobs // clients + (1 if k < jobs % clients else 0) for k in range(clients)]
    t0 = time.perf_counter()
    await asyncio.gather(*(client_task(base, scenario, n, k, stats) for k, n in enumerate(per)))
    return stats, time.perf_counter() - t0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--jobs", type=int, default=200)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--max-queue", type=int, default=64)
    parser.add_argument("--client-nice", type=int, default=0)
    parser.add_argument(
        "--samples-out",
        type=Path,
        default=None,
        help="append this run's server-side submit times (ms, one JSON list per line) to "
        "this file, so several runs' samples can be pooled",
    )
    args = parser.parse_args()
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="anatomap-load-") as tmp:
        data = Path(tmp) / "data"
        (scenario,) = seed_store(data)
        server = Server(
            data, ANATOMAP_WORKERS=str(args.workers), ANATOMAP_MAX_QUEUE=str(args.max_queue)
        ).start()
        if args.client_nice:
            os.nice(args.client_nice)  # the server and its workers keep their priority
        try:
            assert server.proc is not None
            cpu_before = session_cpu_s(server.proc.pid)
            client_before = resource.getrusage(resource.RUSAGE_SELF)
            stats, wall = asyncio.run(run(server.url, scenario, args.clients, args.jobs))
            client_after = resource.getrusage(resource.RUSAGE_SELF)
            cpu_after = session_cpu_s(server.proc.pid)
            with server.client() as c:
                states = Counter(
                    j["state"] for j in c.get("/jobs", params={"limit": 1000}).json()["jobs"]
                )
        finally:
            server.stop()
    load_before = os.getloadavg()
    if args.samples_out is not None:
        with args.samples_out.open("a") as f:
            f.write(json.dumps(stats.server_ms) + "\n")
    summary: dict[str, Any] = {
        "clients": args.clients,
        "jobs": args.jobs,
        "workers": args.workers,
        "max_queue": args.max_queue,
        "client_nice": args.client_nice,
        "accepted": len(stats.submit_ms),
        "submit_ms_p50": pct(stats.submit_ms, 50),
        "submit_ms_p99": pct(stats.submit_ms, 99),
        "submit_server_ms_p50": pct(stats.server_ms, 50),
        "submit_server_ms_p99": pct(stats.server_ms, 99),
        "sse_lag_ms_p50": pct(stats.lag_ms, 50),
        "sse_lag_ms_p99": pct(stats.lag_ms, 99),
        "sse_lag_ms_max": max(stats.lag_ms) if stats.lag_ms else None,
        "sse_live_events": len(stats.lag_ms),
        "completed_via_sse": dict(stats.final),
        "server_job_states": dict(states),
        "throttled_429": stats.throttled,
        "other_errors": len(stats.errors),
        "error_samples": stats.errors[:5],
        "wall_s": round(wall, 2),
        # CPU seconds during the run; on 2 cores at most 2 × wall_s exist in all.
        "cpu_s_clients": round(
            client_after.ru_utime
            + client_after.ru_stime
            - client_before.ru_utime
            - client_before.ru_stime,
            2,
        ),
        "cpu_s_server": round(cpu_after["server"] - cpu_before["server"], 2),
        "cpu_s_workers": round(cpu_after["workers"] - cpu_before["workers"], 2),
        "jobs_per_s": round(len(stats.submit_ms) / wall, 2),
        # 1/5/15-minute load averages at the start and at the end of the run.
        "load_average_start": [round(x, 2) for x in load_start],
        "load_average_end": [round(x, 2) for x in load_before],
    }
    if stats.submit_ms:
        summary["submit_ms_mean"] = round(statistics.fmean(stats.submit_ms), 2)
    for key, value in summary.items():
        print(f"{key:>20}: {value}")
    print(json.dumps(summary))
    return 0 if not stats.errors and len(stats.submit_ms) == args.jobs else 1


if __name__ == "__main__":
    sys.exit(main())
