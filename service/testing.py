"""A real anatomap server in a subprocess on 127.0.0.1, and small SSE / job helpers.

Used by the service tests and ``benchmarks/load_benchmark.py``. The server is started
exactly as ``anatomap serve`` runs it (``python -m anatomap.cli.commands.serve``), with its
own session so that teardown can reap its worker processes.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx

from anatomap.planner.scenario import save_scenario

TINY_CONFIG: dict[str, Any] = {"map": {"hinges": [9, 9, 6], "lattice_mm": 4.0}}
REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def seed_store(data_dir: Path, *seeds: int) -> list[str]:
    """Save tiny scenarios into ``data_dir/scenarios``; returns their ids."""
    from anatomap.planner.testing import tiny_scenario

    ids = []
    for seed in seeds or (0,):
        scn = tiny_scenario(seed=seed)
        save_scenario(scn, data_dir / "scenarios")
        ids.append(scn.id)
    return ids


class Server:
    """``python -m anatomap.cli.commands.serve`` on a free port with ``data_dir``."""

    def __init__(self, data_dir: Path, **env: str) -> None:
        self.data_dir = data_dir
        self.env = env
        self.port = 0
        self.proc: subprocess.Popen[bytes] | None = None
        self.log_path = data_dir / "server.log"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout_s: float = 60.0, *, port: int | None = None) -> Server:
        """Start on a free port, or on ``port`` (e.g. the same one again after a crash)."""
        self.port = port or free_port()
        env = {**os.environ, "PYTHONPATH": str(REPO), **self.env}
        env.setdefault("ANATOMAP_WORKERS", "2")
        self.data_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "ab")  # noqa: SIM115 - owned by the child
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "anatomap.cli.commands.serve",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--data",
                str(self.data_dir),
                "--log-level",
                "warning",
            ],
            cwd=REPO,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited early:\n{self.log_path.read_text()}")
            try:
                if httpx.get(self.url + "/health", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"server did not start:\n{self.log_path.read_text()}")

    def kill9(self) -> None:
        """``kill -9`` the server process alone (its pool workers die with it)."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        # anything left in the session we started (workers, resource tracker)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc = None

    def client(self, token: str | None = None) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=30.0)


def sse(
    client: httpx.Client, path: str, last_event_id: str | None = None, timeout_s: float = 120.0
) -> Iterator[dict[str, Any]]:
    """Parse an SSE stream into ``{"id", "event", "data"}`` dicts (``data`` decoded JSON)."""
    headers = {"Last-Event-ID": last_event_id} if last_event_id is not None else {}
    with client.stream("GET", path, headers=headers, timeout=timeout_s) as resp:
        resp.raise_for_status()
        event: dict[str, Any] = {}
        data: list[str] = []
        for line in resp.iter_lines():
            if line == "":
                if data:
                    event["data"] = json.loads("\n".join(data))
                    yield event
                event, data = {}, []
            elif line.startswith(":"):
                continue
            else:
                name, _, value = line.partition(":")
                value = value[1:] if value.startswith(" ") else value
                if name == "data":
                    data.append(value)
                else:
                    event[name] = value


def follow(client: httpx.Client, job_id: str, **kw: Any) -> list[dict[str, Any]]:
    """All SSE events of a job until its stream ends."""
    return list(sse(client, f"/jobs/{job_id}/events", **kw))


def wait_state(
    client: httpx.Client, job_id: str, states: set[str], timeout_s: float = 60.0
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = client.get(f"/jobs/{job_id}").json()
        if job["state"] in states:
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} not in {states} after {timeout_s}s: {job}")


def submit(client: httpx.Client, scenario_id: str, **body: Any) -> httpx.Response:
    payload = {"scenario_id": scenario_id, "method": "ours", "seed": 0, **TINY_CONFIG, **body}
    return client.post("/jobs", json=payload)
