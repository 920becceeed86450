"""anatomap.client against a real server on 127.0.0.1: jobs, sessions, retries."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from anatomap.client import AnatomapClient, ApiError
from anatomap.service.testing import TINY_CONFIG, Server, seed_store


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    data = tmp_path / "data"
    seed_store(data, 0)
    srv = Server(data, ANATOMAP_WORKERS="1", ANATOMAP_API_TOKENS="tok").start()
    try:
        yield srv
    finally:
        srv.stop()
        log = srv.log_path.read_text()
        assert "Traceback" not in log, log[-3000:]


class LoseFirstAnswer(httpx.BaseTransport):
    """A real transport that delivers the first observation to the server and then
    loses its answer (as a timeout would), so the client must retry it."""

    def __init__(self) -> None:
        self.inner = httpx.HTTPTransport()
        self.lost: list[bytes] = []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = self.inner.handle_request(request)
        if request.url.path.endswith("/observations") and not self.lost:
            response.read()
            self.lost.append(request.content)
            raise httpx.ReadTimeout("answer lost", request=request)
        return response

    def close(self) -> None:
        self.inner.close()


def test_a_retried_observation_is_applied_once(server: Server) -> None:
    lossy = LoseFirstAnswer()
    with (
        AnatomapClient(server.url, token="tok", transport=lossy, backoff_s=0.05) as api,
        AnatomapClient(server.url, token="tok") as plain,
    ):
        s = api.create_session("tiny-0-0", start_vertex=7, config=TINY_CONFIG)
        twin = plain.create_session("tiny-0-0", start_vertex=7, config=TINY_CONFIG)
        step = s.simulate()
        assert len(lossy.lost) == 1 and b'"seq":0' in lossy.lost[0]
        assert step.seq == 0 and s.next_seq == 1
        assert step == twin.simulate()  # applied once: the same next segment as the twin
        lines = (server.data_dir / "sessions" / s.id / "observations.jsonl").read_text()
        assert len(lines.splitlines()) == 1
        assert api.last_server_ms is not None and api.last_server_ms > 0


def test_jobs_and_errors_through_the_client(server: Server) -> None:
    with AnatomapClient(server.url, token="tok") as api:
        job = api.submit_job("tiny-0-0", "ours", start_vertex=3, config=TINY_CONFIG)
        done = api.wait_job(job["id"], timeout_s=120)
        assert done["state"] == "succeeded", done
        result = api.job_result(job["id"])
        assert result["start_vertex"] == 3 and result["path"][0] == 3
        events = list(api.job_events(job["id"]))
        assert events[-1]["data"]["state"] == "succeeded"
        assert api.job_log(job["id"])[:5] == b"\x89MCAP"
        assert any(j["id"] == job["id"] for j in api.jobs(state="succeeded"))
        with pytest.raises(ApiError) as err:
            api.submit_job("tiny-0-0", config={"map": {"hinges": [500, 9, 6]}})
        assert err.value.status == 422 and err.value.fields == ["map.hinges.0"]
        s = api.create_session("tiny-0-0", start_vertex=7, config=TINY_CONFIG)
        with pytest.raises(ApiError) as err:
            s.observe([{"points_mm": [[0.0, 0.0]], "labels": [True]}])
        assert err.value.status == 422 and err.value.fields == ["poses.0.points_mm.0"]
        assert s.next_seq == 0  # a refused observation does not use up its seq
        m = s.map(npz=True)
        assert m["occupancy"].shape == m["ei"].shape == (len(m["query_points_mm"]),)
        s.delete()
        with pytest.raises(ApiError) as err:
            s.state()
        assert err.value.status == 404
    with AnatomapClient(server.url) as anon, pytest.raises(ApiError) as err:
        anon.create_session("tiny-0-0")
    assert err.value.status == 401
