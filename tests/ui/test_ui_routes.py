"""The UI router against a real server: static files, plotly, the geometry, occupancy and
report routes, their auth and their refusals."""

from __future__ import annotations

import numpy as np

from anatomap.planner.evaluation.html_report import write_html_report
from anatomap.service.testing import follow, submit
from anatomap.service.ui import decimate, project
from anatomap.service.ui.testing import wait_for

DOC = {
    "summary": {"ours": {"trials": 1, "reached": 1}},
    "trials": [
        {
            "method": "ours",
            "scenario": "tiny-0-0",
            "reached": True,
            "arc_length_mm": 100.0,
            "auprc": 0.5,
            "detection_curve": [[0.0, 0.0], [100.0, 0.95]],
        }
    ],
}


def test_pages_plotly_and_refusals(server) -> None:
    s = server()
    with s.client() as c:
        index = c.get("/ui/")
        assert index.status_code == 200 and 'type="module"' in index.text
        assert "default-src 'self'" in index.headers["content-security-policy"]
        assert c.get("/ui", follow_redirects=False).status_code == 307
        js = c.get("/ui/vendor/plotly.min.js")
        assert js.status_code == 200 and len(js.content) > 1_000_000
        assert c.get("/ui/static/main.js").headers["content-type"].startswith("text/javascript")
        missing = c.get("/ui/static/..%2Fapp.py")
        assert missing.status_code == 404
        assert c.get("/ui/static/nothing.js").json()["detail"] == "no UI file 'nothing.js'"
        geo = c.get("/ui/api/scenarios/nope/geometry")
        assert geo.status_code == 404 and "nope" in geo.json()["detail"]
        # the UI routes stay out of the API's OpenAPI document
        assert not any(p.startswith("/ui") for p in c.get("/openapi.json").json()["paths"])


def test_geometry_occupancy_and_reports(server) -> None:
    s = server()
    write_html_report(s.data_dir / "evals" / "run1" / "report.html", DOC)
    (s.data_dir / "evals" / "run1" / "results.json").write_text("{}")
    with s.client() as c:
        geo = c.get("/ui/api/scenarios/tiny-0-0/geometry").json()
        n = geo["counts"]["vertices"]
        assert len(geo["workspace"]["positions_mm"]) == n == 625
        assert len(geo["workspace"]["tumor_points_in_reach"]) == n
        assert max(geo["workspace"]["tumor_points_in_reach"]) > 0
        assert geo["mesh"]["faces"] and len(geo["tumors"]["points_mm"]) == 1000

        job = submit(c, "tiny-0-0", stop={"max_iterations": 4}).json()
        early = c.get(f"/ui/api/jobs/{job['id']}/occupancy")
        assert early.status_code in (200, 404)  # 404 until an iteration is logged
        events = follow(c, job["id"])
        assert events[-1]["data"]["state"] == "succeeded"
        its = [e["data"]["iteration"] for e in events if e["event"] == "iteration"]
        last = its[-1]
        occ = c.get(f"/ui/api/jobs/{job['id']}/occupancy").json()
        assert occ["iteration"] == last and occ["axis"] in "xyz"
        grid = np.array([[np.nan if v is None else v for v in row] for row in occ["max"]])
        assert grid.shape == (len(occ["v_mm"]), len(occ["u_mm"]))
        assert np.nanmin(grid) >= 0.0 and np.nanmax(grid) <= 1.0
        first = c.get(f"/ui/api/jobs/{job['id']}/occupancy?iteration={its[0]}&axis=x").json()
        assert first["iteration"] == its[0] and first["axis"] == "x"
        gone = c.get(f"/ui/api/jobs/{job['id']}/occupancy?iteration=999")
        assert gone.status_code == 404 and "no logged iteration 999" in gone.json()["detail"]

        reports = c.get("/ui/api/reports").json()["reports"]
        assert [r["path"] for r in reports] == ["evals/run1/report.html"]
        assert reports[0]["has_results"]
        body = c.get("/ui/api/reports/file", params={"path": "evals/run1/report.html"})
        assert body.status_code == 200 and "anatomap evaluation" in body.text
        for bad in ("../report.html", "evals/run1/results.json", "/etc/passwd", "jobs.sqlite3"):
            r = c.get("/ui/api/reports/file", params={"path": bad})
            assert r.status_code == 404, (bad, r.text)


def test_api_routes_need_the_token(server) -> None:
    s = server(ANATOMAP_API_TOKENS="tok")
    with s.client() as anon, s.client("tok") as ok:
        assert anon.get("/ui/").status_code == 200  # the page: only code, shows a prompt
        for path in ("/ui/api/reports", "/ui/api/scenarios/tiny-0-0/geometry"):
            assert anon.get(path).status_code == 401
            assert ok.get(path).status_code == 200


def test_reports_page_opens_a_report(server, browser) -> None:
    s = server()
    write_html_report(s.data_dir / "evals" / "report.html", DOC)
    browser.get(f"{s.url}/ui/#/reports")
    wait_for(browser, "document.querySelector('#report-list button')", what="the report list")
    browser.find_element("css selector", "#report-list button").click()
    wait_for(browser, "!document.getElementById('report-frame').hidden")
    browser.switch_to.frame(browser.find_element("id", "report-frame"))
    report = wait_for(browser, "window.anatomapReport", 60, "the report inside the frame")
    assert report["methods"] == ["ours"]
    browser.switch_to.default_content()


def test_decimate_and_project() -> None:
    rng = np.random.default_rng(0)
    v = rng.normal(size=(3000, 3)) * 50
    f = rng.integers(0, 3000, size=(9000, 3))
    v2, f2 = decimate(v, f, 2000)
    assert len(f2) <= 2000 and f2.max() < len(v2)
    same_v, same_f = decimate(v, f[:100], 2000)
    assert same_f.shape == (100, 3) and same_v.shape == v.shape
    pts = np.array([[x, y, z] for x in (0.0, 4.0) for y in (0.0, 4.0, 8.0) for z in (0.0, 4.0)])
    vals = np.arange(len(pts), dtype=float) / len(pts)
    out = project(pts, vals, "z")
    assert out["lattice_mm"] == 4.0 and out["u_mm"] == [0.0, 4.0] and out["v_mm"] == [0, 4, 8]
    assert out["max"][0][0] == round(vals[1], 4)  # max over z at (x=0, y=0)
