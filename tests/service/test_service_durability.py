"""kill -9 the server while a job runs; after a restart nothing accepted is lost."""

from __future__ import annotations

import os
import time

import pytest

from anatomap.service.testing import Server, follow, submit, wait_state

#: A long job: the paper's per-look evidence (the default per-point model can reach a
#: 100 % target on the tiny scenario within a few iterations).
LONG = {
    "stop": {"detection_target": 1.0, "max_iterations": 40, "max_length_mm": 100000.0},
    "map": {"hinges": [9, 9, 6], "lattice_mm": 4.0, "evidence": "per-look"},
}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead too
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def _children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(entry))
            except (OSError, ValueError, IndexError):
                continue
    return out


def test_kill9_while_running_then_restart(make_server, tmp_path) -> None:
    server: Server = make_server("crash", ANATOMAP_WORKERS="1")
    with server.client() as c:
        running = submit(c, "tiny-0-0", seed=5, **LONG).json()["id"]
        queued = [submit(c, "tiny-0-0", seed=s).json()["id"] for s in (6, 7)]
        for _event in follow_until_iteration(c, running):
            break
        assert c.get(f"/jobs/{running}").json()["state"] == "running"
    assert server.proc is not None
    workers = _children(server.proc.pid)
    server.kill9()
    time.sleep(0.5)
    assert not any(_alive(p) for p in workers), "pool workers outlived the server"

    server.start()
    with server.client() as c:
        jobs = {j["id"]: j for j in c.get("/jobs").json()["jobs"]}
        assert set(jobs) == {running, *queued}
        final = wait_state(c, running, {"succeeded", "failed"}, timeout_s=90)
        if final["state"] == "failed":
            assert final["error"] and "restart" in final["error"]
        else:
            assert final["attempts"] == 2
        events = follow(c, running)
        states = [e["data"]["state"] for e in events if e["event"] == "state"]
        assert states[-1] == final["state"]
        assert "queued" in states[1:]  # re-queued after the crash, with a reason
        for job_id in queued:
            assert wait_state(c, job_id, {"succeeded"}, timeout_s=90)["state"] == "succeeded"
        if final["state"] == "succeeded":
            result = c.get(f"/jobs/{running}/result").json()
            iterations = [
                e for e in events if e["event"] == "iteration" and e["data"]["attempt"] == 2
            ]
            assert result["iterations"] == len(iterations)
            assert c.get(f"/jobs/{running}/log.mcap").status_code == 200


def follow_until_iteration(c, job_id):
    from anatomap.service.testing import sse

    for event in sse(c, f"/jobs/{job_id}/events"):
        if event["event"] == "iteration":
            yield event


def test_graceful_stop_requeues_without_spending_an_attempt(make_server) -> None:
    server: Server = make_server("graceful", ANATOMAP_WORKERS="1")
    with server.client() as c:
        # Never done by its stop rule, so it runs its 1000 iterations (~10 s on the tiny
        # scenario): it outlasts uvicorn's 5 s grace on any machine.
        longer = {
            "stop": {**LONG["stop"], "rule": "map", "map_residual": 0.0, "max_iterations": 1000},
            "map": LONG["map"],
        }
        job_id = submit(c, "tiny-0-0", seed=8, **longer).json()["id"]
        with c.stream("GET", f"/jobs/{job_id}/events") as stream:  # held open across the stop
            for line in stream.iter_lines():
                if line.startswith("event: iteration"):
                    break
            t0 = time.monotonic()
            server.stop()  # SIGTERM: must not wait for the job or the open stream
            assert time.monotonic() - t0 < 12  # uvicorn gives open streams 5 s
    server.start()
    with server.client() as c:
        final = wait_state(c, job_id, {"succeeded", "failed"}, timeout_s=90)
        assert final["state"] == "succeeded" and final["attempts"] == 1, final
        states = [e["data"]["state"] for e in follow(c, job_id) if e["event"] == "state"]
        assert states == ["queued", "running", "queued", "running", "succeeded"], states


@pytest.mark.slow
def test_a_killed_worker_process_is_replaced_and_the_job_rerun(make_server) -> None:
    server: Server = make_server("worker-death", ANATOMAP_WORKERS="1")
    with server.client() as c:
        job_id = submit(c, "tiny-0-0", seed=9, **LONG).json()["id"]
        for _ in follow_until_iteration(c, job_id):
            break
        assert server.proc is not None
        killed = False
        for pid in _children(server.proc.pid):
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if b"anatomap.service.workerproc" in f.read():  # a pool worker
                    os.kill(pid, 9)
                    killed = True
        assert killed, "found no pool worker to kill"
        final = wait_state(c, job_id, {"succeeded", "failed"}, timeout_s=120)
        assert final["state"] == "succeeded" and final["attempts"] == 2, final
        states = [e["data"]["state"] for e in follow(c, job_id) if e["event"] == "state"]
        assert states == ["queued", "running", "queued", "running", "succeeded"]
        assert submit(c, "tiny-0-0", seed=10).status_code == 202  # the new pool works
