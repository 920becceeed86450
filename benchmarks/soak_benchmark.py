"""Soak benchmark of the REST service under a hostile mix (not a timed test).

A real ``anatomap serve`` (tokens set) on 127.0.0.1 with a tiny scenario; ``--clients``
threads for ``--seconds`` each loop over a random mix of

- valid sensing jobs (a few iterations), followed to the end over SSE;
- hostile jobs: the known bad bodies (NaN, ±Infinity, float edges, lone surrogates,
  strings for numbers) and work-limit violations (422 expected), no token (401),
  oversized bodies (413);
- cancels of jobs that spend seconds inside their first iteration;
- SSE readers that reset their connection mid-stream;
- uploads of a small LiTS-format phantom pair (an ingestion job each).

Twice in the middle the server is killed with ``kill -9`` and restarted on the same
data. A request that fails to connect during a restart is retried and counted apart.

At the end it waits for every accepted job to reach a final state and reports: 5xx
count, lost jobs (accepted, then missing or never final), orphan workers of the killed
servers, peak RSS of the server and of the workers (sampled from /proc), p50/p99 submit
latency (client side and the server's ``Server-Timing``), and the load average. The last
line is the JSON summary.

    python benchmarks/soak_benchmark.py [--clients 20] [--seconds 240] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import struct
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anatomap.service.testing import TINY_CONFIG, Server, seed_store

TOKEN = "soak-secret"
SCENARIO = "tiny-0-0"
QUICK = {**TINY_CONFIG, "stop": {"max_iterations": 4}}
SLOW = {"map": {"hinges": [9, 9, 6], "lattice_mm": 1.5}, "stop": {"min_tumor_radius_mm": 15.0}}
HOSTILE = [
    b'{"scenario_id": "tiny-0-0", "seed": NaN}',
    b'{"scenario_id": "tiny-0-0", "seed": "1"}',
    b'{"scenario_id": "tiny-0-0", "map": {"hinges": "222"}}',
    b'{"scenario_id": "tiny-0-0", "sensor": {"depth_mm": Infinity}}',
    b'{"scenario_id": "tiny-0-0", "sensor": {"depth_mm": 1e309}}',
    b'{"scenario_id": "tiny-0-0", "sensor": {"depth_mm": 200, "half_angle_deg": 85}}',
    b'{"scenario_id": "tiny-0-0", "map": {"length_scale_factor": 10, "truncate": 5}}',
    b'{"scenario_id": "tiny-0-0", "planner": {"step_mm": 0.1, "replan_mm": 100000}}',
    b'{"scenario_id": "tiny-0-0", "map": {"lattice_mm": 1.0}}',
    b'{"scenario_id": "\\ud800", "\\udfff": NaN}',
    b'{"scenario_id": "tiny-0-0", "seed": 1' + b"0" * 400 + b"}",
    b"[NaN]",
    b"\xff\xfe",
]


def pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    ordered = sorted(values)
    return round(ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))], 2)


def rss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def workers_of(server_pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            environ = (entry / "environ").read_bytes().split(b"\0")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if f"ANATOMAP_SERVER_PID={server_pid}".encode() in environ and state != "Z":
            found.append(int(entry.name))
    return found


class Soak:
    def __init__(self, server: Server, seconds: float, phantom: tuple[Path, Path]) -> None:
        self.server = server
        self.deadline = time.monotonic() + seconds
        self.phantom = phantom
        self.lock = threading.Lock()
        self.statuses: Counter[int] = Counter()
        self.actions: Counter[str] = Counter()
        self.five_xx: list[str] = []
        self.unexpected: list[str] = []
        self.accepted: set[str] = set()
        self.submit_ms: list[float] = []
        self.server_ms: list[float] = []
        self.connect_retries = 0
        self.restarting = threading.Event()

    # ------------------------------------------------------------ plumbing
    def request(self, method: str, path: str, **kw: Any) -> httpx.Response | None:
        headers = {"Authorization": f"Bearer {TOKEN}", **kw.pop("headers", {})}
        for _ in range(100):
            try:
                with httpx.Client(base_url=self.server.url, timeout=60) as c:
                    t0 = time.perf_counter()
                    resp = c.request(method, path, headers=headers, **kw)
                    ms = (time.perf_counter() - t0) * 1e3
            except httpx.HTTPError:
                with self.lock:
                    self.connect_retries += 1
                time.sleep(0.3)
                continue
            with self.lock:
                self.statuses[resp.status_code] += 1
                if resp.status_code >= 500:
                    self.five_xx.append(f"{method} {path} -> {resp.status_code} {resp.text[:200]}")
                if method == "POST" and path == "/jobs" and resp.status_code == 202:
                    self.submit_ms.append(ms)
                    timing = resp.headers.get("server-timing", "")
                    if "dur=" in timing:
                        self.server_ms.append(float(timing.split("dur=")[1]))
            return resp
        return None

    def expect(self, resp: httpx.Response | None, codes: tuple[int, ...], what: str) -> None:
        if resp is not None and resp.status_code not in codes:
            with self.lock:
                self.unexpected.append(f"{what}: {resp.status_code} {resp.text[:160]}")

    def accept(self, resp: httpx.Response | None) -> str | None:
        if resp is not None and resp.status_code == 202:
            job_id = str(resp.json()["id"])
            with self.lock:
                self.accepted.add(job_id)
            return job_id
        return None

    # ------------------------------------------------------------ actions
    def valid_job(self, rng: random.Random) -> None:
        body = {"scenario_id": SCENARIO, "seed": rng.randrange(1000), **QUICK}
        resp = self.request("POST", "/jobs", json=body)
        self.expect(resp, (202, 429), "valid job")
        job_id = self.accept(resp)
        if job_id and rng.random() < 0.5:
            self.follow(job_id)

    def follow(self, job_id: str) -> None:
        try:
            with httpx.Client(base_url=self.server.url, timeout=120) as c:
                headers = {"Authorization": f"Bearer {TOKEN}"}
                with c.stream("GET", f"/jobs/{job_id}/events", headers=headers) as resp:
                    with self.lock:
                        self.statuses[resp.status_code] += 1
                    for _ in resp.iter_lines():
                        if time.monotonic() > self.deadline:
                            break
        except httpx.HTTPError:
            pass  # the server was killed under us

    def hostile_job(self, rng: random.Random) -> None:
        body = rng.choice(HOSTILE)
        resp = self.request(
            "POST", "/jobs", content=body, headers={"Content-Type": "application/json"}
        )
        self.expect(resp, (400, 422), f"hostile {body[:50]!r}")

    def no_token(self, rng: random.Random) -> None:
        method, path = rng.choice(
            [
                ("POST", "/jobs"),
                ("GET", "/jobs"),
                ("HEAD", "/scenarios"),
                ("OPTIONS", "/jobs"),
                ("DELETE", "/jobs/" + "0" * 32),
            ]
        )
        try:
            with httpx.Client(base_url=self.server.url, timeout=30) as c:
                resp = c.request(method, path, content=b"{" * 100_000)
        except httpx.HTTPError:
            return
        with self.lock:
            self.statuses[resp.status_code] += 1
        self.expect(resp, (401,), f"no token {method} {path}")

    def too_large(self, rng: random.Random) -> None:
        resp = self.request(
            "POST", "/jobs", content=b" " * (2 << 20), headers={"Content-Type": "application/json"}
        )
        self.expect(resp, (413,), "oversized body")

    def cancel(self, rng: random.Random) -> None:
        resp = self.request("POST", "/jobs", json={"scenario_id": SCENARIO, **SLOW})
        job_id = self.accept(resp)
        if job_id is None:
            return
        time.sleep(rng.uniform(0.0, 3.0))
        resp = self.request("DELETE", f"/jobs/{job_id}")
        self.expect(resp, (200, 202, 409), "cancel")

    def sse_reset(self, rng: random.Random) -> None:
        with self.lock:
            known = list(self.accepted)
        if not known:
            return
        job_id = rng.choice(known)
        try:
            sock = socket.create_connection(("127.0.0.1", self.server.port), timeout=10)
            sock.sendall(
                f"GET /jobs/{job_id}/events HTTP/1.1\r\nHost: x\r\n"
                f"Authorization: Bearer {TOKEN}\r\n\r\n".encode()
            )
            sock.recv(512)
            time.sleep(rng.uniform(0, 0.5))
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            sock.close()
        except OSError:
            pass

    def upload(self, rng: random.Random) -> None:
        volume, segmentation = self.phantom
        files = {
            "volume": (volume.name, volume.read_bytes()),
            "segmentation": (segmentation.name, segmentation.read_bytes()),
        }
        resp = self.request("POST", "/scenarios", files=files)
        self.expect(resp, (202, 429), "upload")
        self.accept(resp)

    def client(self, seed: int) -> None:
        rng = random.Random(seed)
        actions = [
            (self.valid_job, 30),
            (self.hostile_job, 25),
            (self.no_token, 10),
            (self.too_large, 5),
            (self.cancel, 10),
            (self.sse_reset, 10),
            (self.upload, 3),
        ]
        funcs, weights = zip(*actions, strict=True)
        while time.monotonic() < self.deadline:
            action = rng.choices(funcs, weights)[0]
            with self.lock:
                self.actions[action.__name__] += 1
            action(rng)
            time.sleep(rng.uniform(0.05, 0.3))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=240.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--kills", type=int, default=2)
    args = parser.parse_args()

    from anatomap.pipeline.phantoms import write_phantoms

    tmp = Path(tempfile.mkdtemp(prefix="anatomap-soak-"))
    data = tmp / "data"
    seed_store(data, 0)
    # The CI gate's second phantom (a liver that passes the plausibility checks).
    (volume, segmentation) = write_phantoms(tmp / "phantoms", 2, 2, shape=(160, 160, 60))[1]
    env = {
        "ANATOMAP_API_TOKENS": TOKEN,
        "ANATOMAP_WORKERS": str(args.workers),
        "ANATOMAP_MAX_QUEUE": "64",
        "ANATOMAP_MAX_ITERATIONS": "1000",
        "ANATOMAP_JOB_TIMEOUT_S": "60",
        # Let the cancel targets in (slow first iteration); the rest keep the defaults.
        "ANATOMAP_MAX_JOB_OPS": "1e14",
    }
    server = Server(data, **env).start()
    soak = Soak(server, args.seconds, (volume, segmentation))
    peaks = {"server_kb": 0, "workers_kb": 0, "worker_max_kb": 0}
    killed: list[int] = []
    stop_sampling = threading.Event()

    def sample() -> None:
        while not stop_sampling.is_set():
            proc = server.proc
            if proc is not None and proc.poll() is None:
                peaks["server_kb"] = max(peaks["server_kb"], rss_kb(proc.pid))
                workers = [rss_kb(p) for p in workers_of(proc.pid)]
                peaks["workers_kb"] = max(peaks["workers_kb"], sum(workers))
                peaks["worker_max_kb"] = max([peaks["worker_max_kb"], *workers])
            time.sleep(0.5)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    t0 = time.monotonic()
    threads = [threading.Thread(target=soak.client, args=(i,)) for i in range(args.clients)]
    for t in threads:
        t.start()
    for k in range(args.kills):
        time.sleep(args.seconds / (args.kills + 1) - (time.monotonic() - t0) % 1)
        assert server.proc is not None
        pid = server.proc.pid
        server.proc.send_signal(signal.SIGKILL)
        server.proc.wait(10)
        killed.append(pid)
        print(f"kill -9 #{k + 1} of server {pid} at +{time.monotonic() - t0:.0f}s", flush=True)
        server.start()
    for t in threads:
        t.join()
    soak_s = time.monotonic() - t0

    # Drain: every accepted job must reach a final state.
    lost: list[str] = []
    final: Counter[str] = Counter()
    drain_deadline = time.monotonic() + 300
    pending = set(soak.accepted)
    with httpx.Client(
        base_url=server.url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30
    ) as c:
        while pending and time.monotonic() < drain_deadline:
            for job_id in list(pending):
                resp = c.get(f"/jobs/{job_id}")
                if resp.status_code == 404:
                    lost.append(job_id)
                    pending.discard(job_id)
                elif resp.json()["state"] in ("succeeded", "failed", "cancelled"):
                    final[resp.json()["state"]] += 1
                    pending.discard(job_id)
            time.sleep(1.0)
    lost += sorted(pending)
    stop_sampling.set()
    orphans = {pid: workers_of(pid) for pid in killed}
    server.stop()
    log = server.log_path.read_text()
    load = os.getloadavg()
    summary = {
        "clients": args.clients,
        "soak_s": round(soak_s, 1),
        "kills": len(killed),
        "requests": sum(soak.statuses.values()),
        "statuses": dict(sorted(soak.statuses.items())),
        "actions": dict(soak.actions),
        "five_xx": len(soak.five_xx),
        "unexpected": len(soak.unexpected),
        "accepted_jobs": len(soak.accepted),
        "final_states": dict(final),
        "lost_jobs": len(lost),
        "orphans": sum(len(v) for v in orphans.values()),
        "connect_retries": soak.connect_retries,
        "peak_rss_mb": {k.removesuffix("_kb"): round(v / 1024, 1) for k, v in peaks.items()},
        "submit_ms": {"p50": pct(soak.submit_ms, 50), "p99": pct(soak.submit_ms, 99)},
        "server_submit_ms": {"p50": pct(soak.server_ms, 50), "p99": pct(soak.server_ms, 99)},
        "tracebacks_in_log": log.count("Traceback"),
        "load_average": [round(x, 2) for x in load],
    }
    for line in soak.five_xx[:10] + soak.unexpected[:10]:
        print("  !", line)
    print(json.dumps(summary))
    ok = not (soak.five_xx or lost or summary["orphans"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
