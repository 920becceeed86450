"""A third-party planner (entry-point plugin) runs as a REST job."""

from __future__ import annotations

from anatomap.planner.testing import install_example_plugin
from anatomap.service.testing import submit, wait_state


def test_plugin_planner_runs_as_a_job(make_server, tmp_path):
    site = tmp_path / "site"
    method = install_example_plugin(site)
    server = make_server(PYTHONPATH=str(site))
    with server.client() as c:
        assert method in c.get("/openapi.json").text
        r = submit(c, "tiny-0-0", method=method, stop={"max_iterations": 40})
        assert r.status_code == 202, r.text
        job = wait_state(c, r.json()["id"], {"succeeded", "failed"}, timeout_s=120)
        assert job["state"] == "succeeded", job
        result = c.get(f"/jobs/{job['id']}/result").json()
        assert result["method"] == method and result["iterations"] > 0
        bad = submit(c, "tiny-0-0", method="not-installed")
        assert bad.status_code == 422 and method in bad.text
