"""The web page in headless Chromium against a real server on 127.0.0.1."""

from __future__ import annotations

import io
import time
from pathlib import Path

import httpx
from PIL import Image

from anatomap.planner.scenario import save_scenario
from anatomap.planner.scenario.synthetic import make_synthetic
from anatomap.service.testing import seed_store
from anatomap.service.ui.testing import (
    assert_local,
    browser_log,
    requested_urls,
    screenshot,
    wait_for,
)

SCENARIO = "tiny-0-0"


def _colours(png: bytes) -> int:
    image = Image.open(io.BytesIO(png)).convert("RGB").resize((200, 150))
    return len(
        set(image.get_flattened_data() if hasattr(image, "get_flattened_data") else image.getdata())
    )


def test_scenario_3d_view_renders(server, browser) -> None:
    s = server()
    browser.get(f"{s.url}/ui/#/scenarios")
    wait_for(browser, f"document.querySelector('tr[data-scenario=\"{SCENARIO}\"]')")
    row = browser.execute_script(
        f"return document.querySelector('tr[data-scenario=\"{SCENARIO}\"]').innerText"
    )
    assert "625" in row and "synthetic-tiny" in row  # vertex count and provenance
    screenshot(browser, "scenarios-list")
    browser.find_element("css selector", f'a[href="#/scenarios/{SCENARIO}"]').click()
    view = wait_for(browser, "window.anatomapUI.view && window.anatomapUI.view.traces")
    assert view == [
        "mesh3d:liver surface",
        "scatter3d:tumors (2)",
        "scatter3d:workspace (tumor points in reach)",
        "scatter3d:anatomy box",
    ]
    # A WebGL canvas exists, plotly's 3D scene holds a live GL context, and it drew.
    gl = browser.execute_script(
        """const gd = document.getElementById('scene3d');
        const canvas = gd.querySelector('.gl-container canvas');
        const scene = gd._fullLayout.scene._scene;
        const ctx = scene && scene.glplot && scene.glplot.gl;
        return {canvas: !!canvas, webgl: !!ctx && !ctx.isContextLost(),
                w: canvas ? canvas.width : 0, traces: gd._fullData.length};"""
    )
    assert gl["canvas"] and gl["webgl"] and gl["w"] > 100 and gl["traces"] == 4, gl
    element = browser.find_element("id", "scene3d")
    assert _colours(element.screenshot_as_png) > 200  # a rendered scene, not a blank box
    screenshot(browser, "scenario-3d")
    assert_local(requested_urls(browser), s.url)


def _set(browser, field: str, value: str) -> None:
    browser.execute_script(
        "const i = document.getElementById(arguments[0]);"
        "const d = i.closest('details'); if (d) d.open = true;"
        "i.scrollIntoView();",
        f"f-{field}",
    )
    box = browser.find_element("id", f"f-{field}")
    box.clear()
    box.send_keys(value)


def test_job_from_form_grows_live_then_finishes_and_replays(server, browser, tmp_path) -> None:
    # A paper-scale layout (3600 vertices) beside the tiny one: its iterations take long
    # enough (~15 ms, and the MCAP log's) for the page to draw the path growing; on the
    # tiny scenario 300 iterations end in about a second, before the page subscribes.
    seed_store(tmp_path / "data", 0)
    paper_scale = make_synthetic(0, seed=7)
    save_scenario(paper_scale, tmp_path / "data" / "scenarios")
    s = server()
    browser.get(f"{s.url}/ui/#/jobs?scenario={paper_scale.id}")
    wait_for(browser, "document.getElementById('f-map.hinges.0')", what="the job form")
    # The form comes from the OpenAPI schema: bounds and defaults on the inputs.
    hinge = browser.find_element("id", "f-map.hinges.0")
    assert (hinge.get_attribute("min"), hinge.get_attribute("max")) == ("2", "64")
    assert hinge.get_attribute("value") == "17"
    methods = browser.execute_script(
        "return [...document.getElementById('f-method').options].map(o => o.value)"
    )
    assert {"ours", "oracle", "boustrophedon"} <= set(methods)
    # Replanning every 3 mm makes many short iterations; the map stop rule with a
    # residual threshold of 0 never stops early, so the job runs its 300 iterations:
    # seconds on this layout, long enough for the page to draw it growing.
    _set(browser, "planner.replan_mm", "3")
    _set(browser, "stop.max_iterations", "300")
    _set(browser, "stop.map_residual", "0")
    browser.execute_script(
        "const s = document.getElementById('f-stop.rule'); s.value = 'map';"
        "s.dispatchEvent(new Event('change', {bubbles: true}));"
    )
    _set(browser, "seed", "3")
    screenshot(browser, "job-form")
    browser.find_element("id", "job-submit").click()
    wait_for(browser, "location.hash.startsWith('#/jobs/') && window.anatomapUI.view", 20)
    job_id = browser.execute_script("return window.anatomapUI.view.id")
    # Live: the path grows over several renders while the job runs, then it finishes.
    seen_running = wait_for(
        browser,
        "window.anatomapUI.view.renders.filter(r => r.state === 'running' && r.pathVertices > 1)"
        ".length >= 2",
        90,
        "two renders of a growing path while running",
    )
    assert seen_running
    screenshot(browser, "job-live")
    wait_for(
        browser, "['succeeded','failed','cancelled'].includes(window.anatomapUI.view.state)", 120
    )
    ui = browser.execute_script("return window.anatomapUI.view")
    assert ui["state"] == "succeeded", (ui["state"], browser_log(browser))
    running = [r["pathVertices"] for r in ui["renders"] if r["state"] == "running"]
    assert len(set(running)) >= 2 and running == sorted(running), running
    with httpx.Client(base_url=s.url) as c:
        result = c.get(f"/jobs/{job_id}/result").json()
    wait_for(browser, f"window.anatomapUI.view.pathVertices === {len(result['path'])}", 10)
    assert ui["iterations"] == result["iterations"]
    # The occupancy projection comes in, the result and MCAP links appear.
    wait_for(browser, "window.anatomapUI.view.occupancyIteration !== null", 20, "occupancy")
    assert browser.find_element("id", "job-result").is_displayed()
    assert browser.find_element("id", "job-mcap").is_displayed()
    assert browser.find_element("id", "job-state").text == "succeeded"
    time.sleep(0.5)
    screenshot(browser, "job-finished")

    # A finished job replays: open it afresh, the path is redrawn iteration by iteration.
    browser.get(f"{s.url}/ui/#/scenarios")
    browser.get(f"{s.url}/ui/#/jobs/{job_id}")
    wait_for(browser, "window.anatomapUI.view && window.anatomapUI.view.replayed", 30, "replay")
    shown = [r["shown"] for r in browser.execute_script("return window.anatomapUI.view.renders")]
    assert len(set(shown)) >= min(3, result["iterations"]) and shown[-1] == result["iterations"]
    screenshot(browser, "job-replayed")
    assert_local(requested_urls(browser), s.url)


def test_token_prompt_when_tokens_set(server, browser) -> None:
    s = server(ANATOMAP_API_TOKENS="s3cret,other")
    browser.get(f"{s.url}/ui/#/scenarios")
    wait_for(browser, "!document.getElementById('login').hidden", what="the token prompt")
    # Nothing but the prompt: no navigation, no scenario data.
    assert not browser.find_element("id", "nav").is_displayed()
    assert browser.execute_script("return document.getElementById('view').innerText") == ""
    screenshot(browser, "token-prompt")
    browser.find_element("id", "token").send_keys("wrong")
    browser.find_element("css selector", "#login-form button").click()
    wait_for(browser, "document.getElementById('login-error').textContent.includes('refused')")
    browser.find_element("id", "token").send_keys("s3cret")
    browser.find_element("css selector", "#login-form button").click()
    wait_for(browser, f"document.querySelector('tr[data-scenario=\"{SCENARIO}\"]')", 20)
    assert browser.execute_script("return sessionStorage.getItem('anatomap.token')") == "s3cret"
    # Asked once: a reload keeps the token (this tab's sessionStorage) and the page;
    # the SSE stream carries it too (a job view follows its events).
    with httpx.Client(base_url=s.url, headers={"Authorization": "Bearer s3cret"}) as c:
        job = c.post(
            "/jobs",
            json={
                "scenario_id": SCENARIO,
                "map": {"hinges": [9, 9, 6]},
                "stop": {"max_iterations": 3},
            },
        ).json()
    browser.get(f"{s.url}/ui/#/jobs/{job['id']}")
    wait_for(browser, "window.anatomapUI.view && window.anatomapUI.view.state === 'succeeded'", 60)
    assert browser.find_element("id", "login").get_attribute("hidden") is not None
    assert browser.execute_script("return window.anatomapUI.view.iterations") >= 1
    screenshot(browser, "token-job")


def test_malformed_upload_shows_the_pipeline_message(server, browser, tmp_path: Path) -> None:
    s = server()
    volume = tmp_path / "volume-1.nii"
    volume.write_bytes(b"this is not a NIfTI file" * 20)
    segmentation = tmp_path / "segmentation-1.nii"
    segmentation.write_bytes(b"\x00" * 400)
    with httpx.Client(base_url=s.url) as c:
        files = {
            "volume": (volume.name, volume.read_bytes()),
            "segmentation": (segmentation.name, segmentation.read_bytes()),
        }
        expected = c.post("/scenarios", files=files)
    assert expected.status_code == 422, expected.text
    detail = expected.json()["detail"]
    browser.get(f"{s.url}/ui/#/scenarios")
    wait_for(browser, "document.getElementById('up-volume')")
    browser.find_element("id", "up-volume").send_keys(str(volume))
    browser.find_element("id", "up-seg").send_keys(str(segmentation))
    browser.find_element("id", "up-submit").click()
    shown = wait_for(
        browser,
        "document.getElementById('upload-result').className === 'error' && "
        "document.getElementById('upload-result').textContent",
    )
    assert shown == detail  # word for word
    assert "volume-1.nii" in shown and str(tmp_path) not in shown
    screenshot(browser, "upload-error")


def test_narrow_window_and_keyboard(server, browser) -> None:
    s = server()
    browser.set_window_size(420, 800)
    browser.get(f"{s.url}/ui/#/jobs?scenario={SCENARIO}")
    wait_for(browser, "document.getElementById('job-submit')")
    # No horizontal scrolling of the page itself at 420 px.
    width = browser.execute_script(
        "return [document.documentElement.scrollWidth, window.innerWidth]"
    )
    assert width[0] <= width[1], width
    # Every form control has a label (the job form here, the upload form below).
    unlabeled = (
        "return [...document.querySelectorAll('form input, form select')]"
        ".filter(i => i.type !== 'hidden' && !i.hidden && !(i.labels && i.labels.length)"
        " && !i.getAttribute('aria-label')).map(i => i.id || i.name)"
    )
    assert browser.execute_script("return document.querySelectorAll('#job-form input').length") > 20
    assert browser.execute_script(unlabeled) == []
    # Tab reaches the submit button by keyboard alone.
    from selenium.webdriver.common.keys import Keys

    body = browser.find_element("tag name", "body")
    for _ in range(60):
        body = browser.switch_to.active_element
        if body.get_attribute("id") == "job-submit":
            break
        body.send_keys(Keys.TAB)
    assert browser.switch_to.active_element.get_attribute("id") == "job-submit"
    screenshot(browser, "narrow-jobs")
    browser.get(f"{s.url}/ui/#/scenarios")
    wait_for(browser, "document.getElementById('up-submit')")
    assert browser.execute_script(unlabeled) == []
    width = browser.execute_script(
        "return [document.documentElement.scrollWidth, window.innerWidth]"
    )
    assert width[0] <= width[1], width
    screenshot(browser, "narrow-scenarios")
