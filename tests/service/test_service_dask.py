"""With ANATOMAP_SCHEDULER set, jobs run on that Dask cluster instead of the local pool."""

from __future__ import annotations

import pytest

from anatomap.service.testing import follow, submit

distributed = pytest.importorskip("distributed")


@pytest.mark.slow
def test_jobs_run_on_a_dask_cluster(make_server) -> None:
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        server = make_server("dask", ANATOMAP_SCHEDULER=cluster.scheduler_address)
        with server.client() as c:
            assert c.get("/health").json()["executor"].startswith("dask:")
            job_id = submit(c, "tiny-0-0", seed=2).json()["id"]
            events = follow(c, job_id)
            assert events[-1]["data"]["state"] == "succeeded", events[-1]
            assert any(e["event"] == "iteration" for e in events)
            assert c.get(f"/jobs/{job_id}/log.mcap").status_code == 200
        server.stop()  # while the cluster is still up, so its client closes cleanly
