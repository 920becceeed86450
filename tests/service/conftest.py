from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from anatomap.service.testing import Server, seed_store


@pytest.fixture
def make_server(tmp_path: Path) -> Iterator:
    """Factory: ``make_server(name, **env)`` → a started :class:`Server` with the tiny
    scenario ``tiny-0-0`` in its store; all are stopped at teardown."""
    servers: list[Server] = []

    def factory(name: str = "data", seeds: tuple[int, ...] = (0,), **env: str) -> Server:
        data = tmp_path / name
        if not (data / "scenarios").exists():
            seed_store(data, *seeds)
        server = Server(data, **env)
        servers.append(server)
        return server.start()

    yield factory
    for server in servers:
        server.stop()
    for server in servers:  # no request may have crashed inside the server
        log = server.log_path.read_text() if server.log_path.exists() else ""
        assert "Traceback" not in log, log[log.index("Traceback") :][:3000]
