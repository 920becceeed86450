"""Bearer tokens: with tokens configured only /health answers without one."""

from __future__ import annotations

import re

import httpx

TOKENS = "first-secret,second-secret"


def _concrete(path: str) -> str:
    path = path.replace("{job_id}", "0" * 32)
    return re.sub(r"\{[^}]+\}", "tiny-0-0", path)


def test_every_endpoint_but_health_needs_a_token(make_server) -> None:
    server = make_server("tokens", ANATOMAP_API_TOKENS=TOKENS)
    anon = httpx.Client(base_url=server.url, timeout=10)
    assert anon.get("/health").status_code == 200
    assert anon.get("/openapi.json").status_code == 401
    assert anon.get("/docs").status_code == 401
    with server.client("second-secret") as ok:
        spec = ok.get("/openapi.json")
        assert spec.status_code == 200
        paths = spec.json()["paths"]
    checked = 0
    for path, operations in paths.items():
        for method in operations:
            url = _concrete(path)
            for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic x"}):
                resp = anon.request(method.upper(), url, headers=headers, json={})
                if path == "/health":
                    assert resp.status_code == 200
                else:
                    assert resp.status_code == 401, (method, url, resp.status_code)
                    assert resp.headers["WWW-Authenticate"] == "Bearer"
            checked += 1
    assert checked >= 10
    with server.client("first-secret") as ok:
        assert ok.get("/scenarios").status_code == 200
        assert ok.get("/jobs").status_code == 200
        assert ok.get("/jobs/" + "0" * 32).status_code == 404
    anon.close()
