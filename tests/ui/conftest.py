"""Fixtures of the browser tests: a real server on 127.0.0.1 and headless Chromium
(see :mod:`anatomap.service.ui.testing`)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from anatomap.service.testing import Server, seed_store
from anatomap.service.ui.testing import make_driver


@pytest.fixture
def browser(tmp_path: Path) -> Iterator[Any]:
    driver = make_driver(tmp_path / "chromium-profile")
    try:
        yield driver
    finally:
        driver.quit()


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Callable[..., Server]]:
    """Factory: ``server(**env)`` → a started server with scenario ``tiny-0-0``."""
    started: list[Server] = []

    def factory(name: str = "data", **env: str) -> Server:
        data = tmp_path / name
        if not (data / "scenarios").exists():
            seed_store(data, 0)
        s = Server(data, **{"ANATOMAP_WORKERS": "1", **env})
        started.append(s)
        return s.start()

    yield factory
    for s in started:
        s.stop()
    for s in started:
        log = s.log_path.read_text() if s.log_path.exists() else ""
        assert "Traceback" not in log, log[log.index("Traceback") :][:3000]
