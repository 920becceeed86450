"""Input validation and limits over HTTP: 404, 422, 429, 413, traversal."""

from __future__ import annotations

import pytest

from anatomap.service.testing import TINY_CONFIG, Server, seed_store, submit, wait_state


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data = tmp_path_factory.mktemp("limits")
    seed_store(data)
    server = Server(
        data, ANATOMAP_WORKERS="1", ANATOMAP_MAX_QUEUE="2", ANATOMAP_MAX_UPLOAD_BYTES="4096"
    )
    yield server.start()
    server.stop()


@pytest.mark.parametrize(
    ("body", "status"),
    [
        ({"scenario_id": "no-such-scenario"}, 404),
        ({"scenario_id": "../scenarios"}, 422),
        ({"scenario_id": ".hidden"}, 422),
        ({"scenario_id": "a/b"}, 422),
        ({"method": "teleport"}, 422),
        ({"seed": -1}, 422),
        ({"start_vertex": 625}, 422),
        ({"start_vertex": -3}, 422),
        ({"planner": {"lam": -1}}, 422),
        ({"planner": {"nonsense": 1}}, 422),
        ({"map": {"hinges": "abc"}}, 422),
        ({"map": {"hinges": 7}}, 422),
        ({"map": {"hinges": [100, 100, 100]}}, 422),
        ({"map": {"lattice_mm": 0.01}}, 422),
        ({"map": {"lattice_mm": 0.6}}, 422),
        ({"map": {"lattice_mm": 1.7}, "sensor": {"depth_mm": 1e4, "half_angle_deg": 89}}, 422),
        ({"stop": {"max_iterations": 10**6}}, 422),
        ({"stop": {"detection_target": "all"}}, 422),
        ({"sensor": {"depth_mm": "deep"}}, 422),
        ({"extra_field": 1}, 422),
    ],
)
def test_job_validation(server, body, status) -> None:
    payload = {"scenario_id": "tiny-0-0", "method": "ours", **TINY_CONFIG, **body}
    before = len(list((server.data_dir / "jobs").iterdir()))
    with server.client() as c:
        resp = c.post("/jobs", json=payload)
        assert resp.status_code == status, resp.text
        assert resp.json()["detail"]
    assert len(list((server.data_dir / "jobs").iterdir())) == before


def test_ids_and_limits(server) -> None:
    with server.client() as c:
        missing = c.get("/scenarios/no-such")
        assert missing.status_code == 404 and str(server.data_dir) not in missing.text
        job = c.post("/jobs", json={"scenario_id": "no-such"})
        assert job.status_code == 404 and str(server.data_dir) not in job.text
        for bad in ("..", ".hidden", "..%2F..%2Fetc", "a%00b"):
            assert c.get(f"/scenarios/{bad}").status_code in (404, 422), bad
            assert c.get(f"/scenarios/{bad}/surface.ply").status_code in (404, 422), bad
        assert c.get("/jobs/../../etc/passwd").status_code in (404, 422)
        assert c.get("/jobs/not-a-hex-id").status_code == 422
        assert c.get("/jobs/" + "a" * 32).status_code == 404
        assert c.get("/jobs/" + "a" * 32 + "/events").status_code == 404

        # Queue limit 2 with one worker: a long job runs, two wait, the next is refused.
        long = {
            "stop": {"detection_target": 1.0, "max_iterations": 400, "max_length_mm": 1e5},
            "map": {"hinges": [9, 9, 6], "lattice_mm": 4.0, "evidence": "per-look"},
        }
        first = submit(c, "tiny-0-0", **long).json()["id"]
        # Running, so out of the queue's count (a submission is fast enough to arrive
        # before the dispatcher has claimed it, and the limit is exact).
        wait_state(c, first, {"running"}, timeout_s=30)
        codes = [submit(c, "tiny-0-0", **long).status_code for _ in range(4)]
        assert codes == [202, 202, 429, 429], codes
        refused = submit(c, "tiny-0-0")
        assert refused.status_code == 429 and refused.headers["Retry-After"]

        # Uploads over 4096 bytes: 413 (declared length, and chunked with no length).
        big = {"volume": ("v.nii", b"\0" * 5000), "segmentation": ("s.nii", b"\0" * 10)}
        assert c.post("/scenarios", files=big).status_code == 413

        def chunks():
            for _ in range(10):
                yield b'--b\r\nContent-Disposition: form-data; name="volume"; filename="v.nii"\r\n'
                yield b"\r\n" + b"\0" * 1000 + b"\r\n"

        resp = c.post(
            "/scenarios",
            content=chunks(),
            headers={"Content-Type": "multipart/form-data; boundary=b"},
        )
        assert resp.status_code == 413
        assert c.post("/scenarios", content=b"not multipart").status_code == 422
        small = {"volume": ("v.txt", b"x"), "segmentation": ("s.nii", b"y")}
        assert c.post("/scenarios", files=small).status_code == 422
        assert c.post("/scenarios", files={"volume": ("v.nii", b"x")}).status_code == 422
        assert not any((server.data_dir / "uploads").iterdir())
        for job in c.get("/jobs").json()["jobs"]:
            if job["state"] in ("queued", "running"):
                c.delete(f"/jobs/{job['id']}")
        assert first
