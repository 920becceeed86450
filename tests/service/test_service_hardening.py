"""Issue 13: the service under hostile or careless clients, one test per failure class,
each against a real ``anatomap serve`` process on 127.0.0.1 (see ``make_server``)."""

from __future__ import annotations

import json
import signal
import socket
import struct
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from anatomap.service.testing import Server, follow, seed_store, submit, wait_state

TOKEN = "hardening-secret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SCENARIO = "tiny-0-0"
#: Limits high enough that the budget accepts jobs which run for a long time (classes 2, 7).
UNBOUNDED = {
    "ANATOMAP_MAX_JOB_OPS": "1e18",
    "ANATOMAP_MAX_JOB_BYTES": "1e15",
    "ANATOMAP_MAX_LATTICE_POINTS": "1000000000000",
    "ANATOMAP_MAX_SENSING_PAIRS": "1e15",
    "ANATOMAP_MAX_ITERATIONS": "5000",
}
#: A job that spends many seconds inside its first iteration (the hideable-tissue
#: erosion by a 40 mm ball on a 1.5 mm lattice), but allocates little.
#: A long job of small iterations and little memory: the map stop rule with a residual
#: threshold of 0 never fires, so it runs its 5000 iterations of 1 mm.
LONG_JOB = {
    "map": {"hinges": [9, 9, 6]},
    "planner": {"replan_mm": 1.0},
    "stop": {"rule": "map", "map_residual": 0.0, "max_iterations": 5000},
}

SLOW_FIRST_ITERATION = {
    "map": {"hinges": [9, 9, 6], "lattice_mm": 1.5},
    "stop": {"min_tumor_radius_mm": 40.0, "max_iterations": 3},
}


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def _workers_of(server_pid: int) -> list[int]:
    """Live processes started for the server ``server_pid`` (its workers)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            environ = (entry / "environ").read_bytes().split(b"\0")
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        if f"ANATOMAP_SERVER_PID={server_pid}".encode() in environ:
            state = stat.rsplit(")", 1)[1].split()[0]
            if state != "Z":
                found.append(int(entry.name))
    return found


def _reset(sock: socket.socket) -> None:
    """Close with RST (SO_LINGER 0), as a client that crashes or loses its network."""
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    sock.close()


# ----------------------------------------------------------------- 1. bounded work


@pytest.mark.parametrize(
    ("section", "fields", "named"),
    [
        ("sensor", {"depth_mm": 200.0, "half_angle_deg": 85.0}, "sensor.half_angle_deg"),
        ("map", {"length_scale_factor": 10.0, "truncate": 5.0}, "map.truncate"),
        ("map", {"lattice_mm": 1.0}, "map.lattice_mm"),
        ("planner", {"step_mm": 0.1, "replan_mm": 100000.0}, "planner.step_mm"),
    ],
)
def test_work_estimate_refuses_single_fields(make_server, section, fields, named) -> None:
    server = make_server("work")
    with server.client() as c:
        resp = submit(c, SCENARIO, **{section: fields})
        assert resp.status_code == 422, resp.text
        body = resp.json()
        assert body["errors"][0]["field"] == named, body
        assert body["detail"].startswith(named)
        assert "ANATOMAP_" in body["detail"]  # says how the limit is configured
        assert submit(c, SCENARIO).status_code == 202  # the defaults are fine


def test_work_estimate_refuses_products_and_limits_are_configurable(make_server) -> None:
    # Each field is within its own bounds; together they are far too much work.
    heavy = {
        "map": {"hinges": [40, 40, 12], "length_scale_factor": 2.0, "truncate": 2.0},
        "stop": {"max_iterations": 1000},
    }
    server = make_server("products")
    with server.client() as c:
        resp = c.post("/jobs", json={"scenario_id": SCENARIO, **heavy})
        assert resp.status_code == 422, resp.text
        assert resp.json()["errors"][0]["field"] == "map.hinges"
        assert "estimated peak memory" in resp.json()["detail"]
        assert "ANATOMAP_MAX_JOB_BYTES" in resp.json()["detail"]
        for fields in ({"hinges": [40, 40, 12]}, {"length_scale_factor": 2.0, "truncate": 2.0}):
            assert submit(c, SCENARIO, map=fields).status_code == 202  # each alone is fine
    relaxed = make_server("products-relaxed", **UNBOUNDED, ANATOMAP_MAX_KERNEL_OFFSETS="1e9")
    with relaxed.client() as c:
        resp = c.post("/jobs", json={"scenario_id": SCENARIO, **heavy})
        assert resp.status_code == 202, resp.text
        c.delete(f"/jobs/{resp.json()['id']}")


# ----------------------------------------------------------------- 2. cancel, limits


def test_cancel_ends_a_job_stuck_in_its_first_iteration(make_server) -> None:
    server = make_server("cancel", **UNBOUNDED, ANATOMAP_CANCEL_GRACE_S="1")
    with server.client() as c:
        job = submit(c, SCENARIO, **SLOW_FIRST_ITERATION).json()
        wait_state(c, job["id"], {"running"})
        time.sleep(1.5)  # inside the first iteration (the world build and the erosion)
        assert c.get(f"/jobs/{job['id']}").json()["progress"]["iteration"] is None
        t0 = time.monotonic()
        assert c.delete(f"/jobs/{job['id']}").status_code == 202
        final = wait_state(c, job["id"], {"cancelled", "failed", "succeeded"}, timeout_s=20)
        assert final["state"] == "cancelled", final
        assert time.monotonic() - t0 < 10
        # The slot got a fresh worker: the next job runs.
        ok = submit(c, SCENARIO, stop={"max_iterations": 2}).json()
        assert wait_state(c, ok["id"], {"succeeded", "failed"}, 120)["state"] == "succeeded"


def test_wall_clock_and_memory_limits_fail_the_job_with_a_reason(make_server) -> None:
    server = make_server("limits", **UNBOUNDED, ANATOMAP_JOB_TIMEOUT_S="3")
    with server.client() as c:
        job = submit(c, SCENARIO, **LONG_JOB).json()
        final = wait_state(c, job["id"], {"failed", "succeeded", "cancelled"}, timeout_s=60)
        assert final["state"] == "failed"
        assert "wall-clock limit of 3 s" in final["error"]
    small = make_server("memory", **UNBOUNDED, ANATOMAP_WORKER_MEMORY_MB="1200")
    with small.client() as c:
        # A cone so wide that its lattice offsets alone need many GB.
        job = submit(c, SCENARIO, sensor={"depth_mm": 200.0, "half_angle_deg": 80.0}).json()
        final = wait_state(c, job["id"], {"failed", "succeeded", "cancelled"}, timeout_s=60)
        assert final["state"] == "failed", final
        assert "out of memory" in final["error"] and "1200 MB" in final["error"]
        assert final["attempts"] == 1  # not retried
        ok = submit(c, SCENARIO, stop={"max_iterations": 2}).json()
        assert wait_state(c, ok["id"], {"succeeded", "failed"}, 120)["state"] == "succeeded"


# ----------------------------------------------------------------- 3. auth before body


def test_no_body_is_read_before_auth_and_json_bodies_are_limited(make_server) -> None:
    server = make_server("body", ANATOMAP_API_TOKENS=TOKEN)
    assert server.proc is not None
    before = _rss_kb(server.proc.pid)
    announced = 200 * 1024 * 1024
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
        head = (
            f"POST /jobs HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            f"Content-Length: {announced}\r\n\r\n"
        )
        sock.sendall(head.encode())
        chunk = b"[" * (1 << 20)
        try:
            for _ in range(8):
                sock.sendall(chunk)
        except OSError:
            pass  # the server answered and closed without reading: fine
        reply = sock.recv(4096)
    assert reply.startswith(b"HTTP/1.1 401"), reply[:200]
    assert _rss_kb(server.proc.pid) - before < 30_000
    with httpx.Client(base_url=server.url, headers=AUTH, timeout=30) as c:
        big = {"scenario_id": SCENARIO, "pad": "x" * (2 * 1024 * 1024)}
        resp = c.post("/jobs", json=big)
        assert resp.status_code == 413 and "ANATOMAP_MAX_BODY_BYTES" in resp.json()["detail"]

        def chunks():  # no Content-Length: counted as it arrives
            for _ in range(3):
                yield b" " * (1 << 20)

        resp = c.post("/jobs", content=chunks(), headers={"Content-Type": "application/json"})
        assert resp.status_code == 413
        assert submit(c, SCENARIO).status_code == 202


# ----------------------------------------------------------------- 4. no 5xx

KNOWN_BAD_BODIES = [
    b'{"scenario_id": "tiny-0-0", "seed": NaN}',
    b'{"scenario_id": "tiny-0-0", "sensor": {"depth_mm": Infinity}}',
    b'{"scenario_id": "tiny-0-0", "sensor": {"depth_mm": -Infinity}}',
    b'{"scenario_id": "tiny-0-0", "sensor": {"depth_mm": 1e309}}',
    b'{"scenario_id": "tiny-0-0", "sensor": {"depth_mm": 1.7976931348623157e308}}',
    b'{"scenario_id": "tiny-0-0", "sensor": {"depth_mm": 5e-324}}',
    b'{"scenario_id": "tiny-0-0", "planner": {"lam": 1e12, "replan_mm": 1e-300}}',
    b'{"scenario_id": "tiny-0-0", "seed": 1' + b"0" * 500 + b"}",
    b'{"scenario_id": "\\ud800"}',
    b'{"scenario_id": "tiny-0-0", "\\udfff": 1}',
    b'{"scenario_id": "tiny-0-0", "map": {"\\ud800\\ud800": NaN}}',
    b'{"scenario_id": "tiny-0-0", "method": "\\u0000\\ud83d"}',
    b'{"scenario_id": "tiny-0-0", "map": {"hinges": [1e400, NaN, -Infinity]}}',
    b'{"scenario_id": "tiny-0-0", "start_vertex": -0.0}',
    b"[NaN]",
    b"NaN",
    b'"\\ud800"',
    b"\xff\xfe\x00",
    b'{"scenario_id": "tiny-0-0"',
]
#: Unicode digits that ``str.isdigit`` accepts and ``int`` refuses (``²`` arrives as the
#: latin-1 byte 0xb2), signs, exponents, huge and hex numbers.
KNOWN_BAD_EVENT_IDS = ["١٢", "²", "\xb2\xb3", "𝟙𝟚", "-1", "+3", "1e3", "9" * 30, "7 8", "0x10"]


def test_known_hostile_inputs_never_give_5xx(make_server) -> None:
    server = make_server("hostile")
    with server.client() as c:
        for body in KNOWN_BAD_BODIES:
            resp = c.post("/jobs", content=body, headers={"Content-Type": "application/json"})
            assert resp.status_code < 500, (body[:80], resp.status_code)
            if resp.status_code == 202:  # a legal job after all: it must end properly
                final = wait_state(c, resp.json()["id"], {"succeeded", "failed"}, 120)
                assert "internal error" not in (final["error"] or ""), final
            json.dumps(resp.json(), ensure_ascii=False).encode("utf-8")  # valid UTF-8 JSON
        job = submit(c, SCENARIO, stop={"max_iterations": 1}).json()
        wait_state(c, job["id"], {"succeeded", "failed"}, 120)
        for value in KNOWN_BAD_EVENT_IDS:
            # On the wire as latin-1 bytes where possible (the server decodes headers so).
            raw = value.encode("latin-1" if max(map(ord, value)) < 256 else "utf-8")
            with c.stream(
                "GET", f"/jobs/{job['id']}/events", headers={"Last-Event-ID": raw}
            ) as resp:
                assert resp.status_code in (200, 422), (value, resp.status_code)
                resp.read()
        # Unicode digits in Content-Length of an upload, and of a JSON body.
        with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
            sock.sendall(b"POST /jobs HTTP/1.1\r\nHost: x\r\nContent-Length: \xb2\r\n\r\n")
            assert not sock.recv(64).startswith(b"HTTP/1.1 5")


# ----------------------------------------------------------------- 5. orphans


def test_no_worker_survives_kill9_whatever_the_timing(tmp_path) -> None:
    data = tmp_path / "orphans"
    seed_store(data, 0)
    delays = [0.0, 0.3, 1.0, 2.5, 4.0]  # before, during and after the workers start
    for delay in delays:
        server = Server(data, ANATOMAP_WORKERS="2", **UNBOUNDED)
        try:
            server.start()
            with server.client() as c:
                for _ in range(2):
                    submit(c, SCENARIO, **SLOW_FIRST_ITERATION)
            time.sleep(delay)
            assert server.proc is not None
            pid = server.proc.pid
            server.proc.send_signal(signal.SIGKILL)
            server.proc.wait(10)
            deadline = time.monotonic() + 5
            while _workers_of(pid) and time.monotonic() < deadline:
                time.sleep(0.1)
            assert _workers_of(pid) == [], f"orphans after kill -9 at +{delay}s"
        finally:
            server.stop()


def test_startup_reaps_workers_recorded_by_a_previous_server(tmp_path) -> None:
    """A worker that somehow outlived its server is killed when the next one starts."""
    import subprocess
    import sys

    from anatomap.service.pool import _start_time

    data = tmp_path / "reap"
    seed_store(data, 0)
    stray = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (data / "workers.json").write_text(
            json.dumps([{"pid": stray.pid, "start": _start_time(stray.pid)}])
        )
        server = Server(data).start()
        try:
            assert stray.wait(10) == -signal.SIGKILL
        finally:
            server.stop()
    finally:
        if stray.poll() is None:
            stray.kill()


# ----------------------------------------------------------------- 6. no internals


def test_unexpected_failure_returns_an_error_id_not_a_traceback(make_server) -> None:
    server = make_server("internal")
    # Corrupt the scenario's arrays behind the manifest's back.
    directory = server.data_dir / "scenarios" / SCENARIO
    for path in directory.iterdir():
        if path.suffix in (".npz", ".npy"):
            path.write_bytes(b"PK\x03\x04 not a zip archive")
    with server.client() as c:
        job = submit(c, SCENARIO).json()
        final = wait_state(c, job["id"], {"failed", "succeeded"}, 60)
    assert final["state"] == "failed"
    error = final["error"]
    assert "Traceback" not in error and 'File "' not in error, error
    assert str(server.data_dir) not in error and "/work" not in error and ".py" not in error
    if error.startswith("internal error"):
        error_id = error.split()[2]
        assert error_id in (server.data_dir / "errors.log").read_text()


# ----------------------------------------------------------------- 7. noise, leftovers


def _upload_reset(port: int) -> None:
    boundary = "xyzzy"
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        head = (
            f"POST /scenarios HTTP/1.1\r\nHost: x\r\nContent-Length: {10 << 20}\r\n"
            f"Content-Type: multipart/form-data; boundary={boundary}\r\n\r\n"
            f'--{boundary}\r\nContent-Disposition: form-data; name="volume"; '
            f'filename="volume-1.nii"\r\n\r\n'
        )
        sock.sendall(head.encode() + b"\0" * (1 << 20))
        time.sleep(0.3)
        _reset(sock)


def test_resets_are_quiet_and_leave_nothing(make_server) -> None:
    server = make_server("resets")
    _upload_reset(server.port)
    with server.client() as c:
        job = submit(c, SCENARIO, stop={"max_iterations": 30}).json()
        for _ in range(3):  # SSE readers that vanish mid-stream
            sock = socket.create_connection(("127.0.0.1", server.port), timeout=10)
            sock.sendall(f"GET /jobs/{job['id']}/events HTTP/1.1\r\nHost: x\r\n\r\n".encode())
            sock.recv(1024)
            _reset(sock)
        wait_state(c, job["id"], {"succeeded", "failed"}, 120)
        time.sleep(1.0)
    deadline = time.monotonic() + 5
    while any((server.data_dir / "uploads").iterdir()) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any((server.data_dir / "uploads").iterdir())
    log = server.log_path.read_text()
    assert "socket.send() raised exception" not in log, log[-2000:]
    assert "Exception in ASGI application" not in log, log[-2000:]


def test_a_retried_job_starts_clean(tmp_path) -> None:
    data = tmp_path / "retry"
    seed_store(data, 0)
    server = Server(data, ANATOMAP_WORKERS="1").start()
    try:
        with server.client() as c:
            job = submit(c, SCENARIO, stop={"max_iterations": 400}).json()
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                progress = c.get(f"/jobs/{job['id']}").json()["progress"]
                if (progress["iteration"] or 0) >= 4:
                    break
                time.sleep(0.05)
        server.kill9()
        job_dir = data / "jobs" / job["id"]
        assert (job_dir / "log-1.mcap").exists()
        server = Server(data, ANATOMAP_WORKERS="1").start()
        with server.client() as c:
            seen = []
            while True:
                state = c.get(f"/jobs/{job['id']}").json()
                if state["attempts"] == 2 and state["state"] in ("queued", "running"):
                    seen.append(state["progress"]["iteration"])
                if state["state"] in ("succeeded", "failed", "cancelled"):
                    break
                time.sleep(0.05)
            assert state["state"] == "succeeded", state
        events = [json.loads(x) for x in (job_dir / "events.jsonl").read_text().splitlines()]
        second = {e["iteration"] for e in events if e["type"] == "iteration" and e["attempt"] == 2}
        assert seen and seen[0] is None  # not attempt 1's iteration
        assert all(i is None or i in second for i in seen)
        names = sorted(p.name for p in job_dir.iterdir())
        assert "log-1.mcap" not in names and "log-1.mcap.size" not in names, names
        assert "log.mcap" in names
    finally:
        server.stop()


# ----------------------------------------------------------------- 8. HEAD, OPTIONS


def test_head_and_options_need_a_token_and_work_with_one(make_server) -> None:
    server = make_server("methods", ANATOMAP_API_TOKENS=TOKEN)
    anon = httpx.Client(base_url=server.url, timeout=10)
    paths = ["/jobs", "/scenarios", f"/scenarios/{SCENARIO}", "/openapi.json", "/nowhere"]
    for path in paths:
        for method in ("HEAD", "OPTIONS", "PATCH", "PUT"):
            resp = anon.request(method, path)
            assert resp.status_code == 401, (method, path, resp.status_code)
            assert "allow" not in resp.headers
    assert anon.head("/health").status_code == 200
    with httpx.Client(base_url=server.url, headers=AUTH, timeout=30) as c:
        job = submit(c, SCENARIO, stop={"max_iterations": 1}).json()
        wait_state(c, job["id"], {"succeeded"}, 120)
        for path in [
            "/jobs",
            f"/jobs/{job['id']}",
            f"/jobs/{job['id']}/events",
            f"/jobs/{job['id']}/result",
            f"/scenarios/{SCENARIO}/surface.ply",
        ]:
            get, head = c.get(path), c.head(path)
            assert head.status_code == get.status_code == 200, (path, head.status_code)
            assert head.content == b""
            assert head.headers["content-type"] == get.headers["content-type"]
        opts = c.options("/jobs")
        assert opts.status_code == 204
        assert set(opts.headers["allow"].split(", ")) == {"GET", "HEAD", "OPTIONS", "POST"}
        assert c.options("/nowhere").status_code == 404
    anon.close()


# ----------------------------------------------------------------- 9. strict types


def test_strings_are_not_numbers_or_tuples(make_server) -> None:
    server = make_server("strict")
    with server.client() as c:
        resp = submit(c, SCENARIO, seed="1")
        assert resp.status_code == 422 and resp.json()["errors"][0]["field"] == "seed"
        resp = submit(c, SCENARIO, map={"hinges": "222"})
        assert resp.status_code == 422 and resp.json()["errors"][0]["field"] == "map.hinges"
        resp = submit(c, SCENARIO, start_vertex=True)
        assert resp.status_code == 422 and resp.json()["errors"][0]["field"] == "start_vertex"
        resp = submit(c, SCENARIO, map={"hinges": [9, 9, 6]})  # JSON lists are tuples
        assert resp.status_code == 202, resp.text
        assert resp.json()["params"]["config"]["map"]["hinges"] == [9, 9, 6]


# ----------------------------------------------------------------- 10. plausibility


def _pair(tmp_path: Path, name: str, labels: np.ndarray, spacing: float = 1.0, dtype=np.int16):
    import nibabel as nib

    affine = np.diag([-spacing, -spacing, spacing, 1.0])
    vol = nib.Nifti1Image(np.zeros(labels.shape, dtype=dtype), affine)
    seg = nib.Nifti1Image(labels.astype(np.uint8), affine)
    for img in (vol, seg):
        img.set_qform(affine, code=1)
        img.set_sform(affine, code=1)
    v, s = tmp_path / f"volume-{name}.nii", tmp_path / f"segmentation-{name}.nii"
    nib.save(vol, v)
    nib.save(seg, s)
    return v, s


def _upload(c: httpx.Client, v: Path, s: Path) -> httpx.Response:
    return c.post(
        "/scenarios",
        files={"volume": (v.name, v.read_bytes()), "segmentation": (s.name, s.read_bytes())},
    )


def test_implausible_anatomy_is_refused_with_a_clear_message(make_server, tmp_path) -> None:
    server = make_server("plausible")
    thin = np.zeros((160, 160, 3), np.uint8)
    thin[40:120, 40:120, :] = 1
    few = np.zeros((96, 96, 64), np.uint8)
    few[48:50, 48:49, 30:31] = 1  # a "liver" of two voxels
    ball = np.zeros((96, 96, 64), np.uint8)
    ball[20:76, 20:76, 10:54] = 1
    with server.client() as c:
        resp = _upload(c, *_pair(tmp_path, "1", thin))
        assert resp.status_code == 422 and "too thin" in resp.json()["detail"]
        assert "volume-1.nii" in resp.json()["detail"]
        resp = _upload(c, *_pair(tmp_path, "2", ball, dtype=np.complex64))
        assert resp.status_code == 422 and "complex" in resp.json()["detail"]
        resp = _upload(c, *_pair(tmp_path, "3", few))
        assert resp.status_code == 202, resp.text
        final = follow(c, resp.json()["id"])[-1]["data"]
        assert final["state"] == "failed"
        assert "segmentation-3.nii" in final["error"] and "cm³" in final["error"], final
        assert str(server.data_dir) not in final["error"]
    assert [p.name for p in (server.data_dir / "scenarios").iterdir()] == [SCENARIO]
