"""Headless Chromium (Debian's ``chromium`` + ``chromium-driver``) driven by selenium, for
the browser tests of the web page (``tests/ui``).

Chromium is started offline-quiet (no update, sync, QUIC, background networking) with a
fresh profile and software WebGL (SwiftShader). Screenshots go to
``build/ui-screenshots/`` (gitignored).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from anatomap.service.testing import REPO

__all__ = [
    "CHROMEDRIVER",
    "CHROME_FLAGS",
    "CHROMIUM",
    "SCREENSHOTS",
    "assert_local",
    "browser_log",
    "make_driver",
    "requested_urls",
    "screenshot",
    "wait_for",
]

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
SCREENSHOTS = REPO / "build" / "ui-screenshots"

#: Flags that keep Chromium quiet on a closed network (no update, sync, QUIC, field
#: trials...), headless with software WebGL (SwiftShader).
CHROME_FLAGS = (
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-default-apps",
    "--disable-extensions",
    "--disable-domain-reliability",
    "--disable-client-side-phishing-detection",
    "--disable-features=OptimizationHints,MediaRouter,Translate,AutofillServerCommunication",
    "--metrics-recording-only",
    "--no-default-browser-check",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-dev-shm-usage",
)


def make_driver(profile: Path, width: int = 1280, height: int = 800) -> Any:
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.exists()]
    if missing:
        raise FileNotFoundError(
            f"{', '.join(missing)} missing: apt-get install -y chromium chromium-driver "
            "(bash .ci/run installs them)"
        )
    options = Options()
    options.binary_location = str(CHROMIUM)
    for flag in CHROME_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={profile}")
    options.add_argument(f"--window-size={width},{height}")
    options.set_capability("goog:loggingPrefs", {"performance": "ALL", "browser": "ALL"})
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    driver.set_window_size(width, height)
    driver.set_script_timeout(30)
    return driver


def screenshot(driver: Any, name: str) -> Path:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    driver.save_screenshot(str(path))
    return path


def wait_for(driver: Any, script: str, timeout_s: float = 30.0, what: str = "") -> Any:
    """Poll ``return (script)`` in the page until truthy; the value."""
    deadline = time.monotonic() + timeout_s
    value = None
    while time.monotonic() < deadline:
        value = driver.execute_script(f"return ({script});")
        if value:
            return value
        time.sleep(0.05)
    logs = browser_log(driver)
    raise AssertionError(
        f"timed out waiting for {what or script} (last {value!r}); console: {logs}"
    )


def browser_log(driver: Any) -> list[str]:
    try:
        return [e["message"] for e in driver.get_log("browser")]
    except Exception:
        return []


def requested_urls(driver: Any) -> list[str]:
    """Every URL the browser asked for since the last call (Chrome's performance log)."""
    urls = []
    for entry in driver.get_log("performance"):
        message = json.loads(entry["message"])["message"]
        if message.get("method") == "Network.requestWillBeSent":
            urls.append(message["params"]["request"]["url"])
        elif message.get("method") == "Network.webSocketCreated":
            urls.append(message["params"]["url"])
    return urls


def assert_local(urls: list[str], origin: str) -> None:
    """No request left ``origin`` (blob:/data: URLs are in-page)."""
    local = ("blob", "data", "chrome")  # in-page URLs and the browser's own resources
    outside = [u for u in urls if not (u.startswith(origin + "/") or u.split(":")[0] in local)]
    assert not outside, f"requests that left {origin}: {outside[:10]}"
