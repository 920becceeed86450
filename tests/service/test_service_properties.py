"""Property-based: whatever a client sends, the server answers without a 5xx (slow suite).

Hypothesis draws JSON bodies around the job schema (NaN, ±Infinity, float edges, huge
integers, lone surrogates, unknown and odd keys, wrong types), raw Last-Event-ID and
Content-Length headers, against one real server process; the known cases are in
``test_service_hardening.py`` (default suite).
"""

from __future__ import annotations

import json
import math
import socket

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

pytestmark = pytest.mark.slow

_FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([1.7976931348623157e308, -1.7976931348623157e308, 5e-324, 1e-300, 0.0]),
)
#: Any code point, lone surrogates (category Cs) included.
_TEXT = st.text(st.one_of(st.characters(), st.characters(categories=["Cs"])), max_size=20)
_SCALARS = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(10**40), max_value=10**40), _FLOATS, _TEXT
)
_FIELDS = {
    "sensor": ["depth_mm", "half_angle_deg"],
    "map": [
        "hinges",
        "length_scale_factor",
        "truncate",
        "lattice_mm",
        "em_iterations",
        "prior_variance",
        "update",
        "cg_rtol",
    ],
    "planner": ["lam", "xi", "replan_mm", "step_mm", "ei_floor"],
    "stop": [
        "rule",
        "detection_target",
        "max_length_mm",
        "max_iterations",
        "min_tumor_radius_mm",
        "map_hideable",
    ],
}
_VALUES = st.recursive(_SCALARS, lambda inner: st.lists(inner, max_size=4), max_leaves=6)


@st.composite
def job_bodies(draw: st.DrawFn) -> object:
    body: dict[str, object] = {}
    if draw(st.booleans()):
        body["scenario_id"] = draw(st.one_of(st.just("tiny-0-0"), _TEXT, _SCALARS))
    for key in draw(st.lists(st.sampled_from(["seed", "start_vertex", "method"]), max_size=3)):
        body[key] = draw(_VALUES)
    for section in draw(st.lists(st.sampled_from(sorted(_FIELDS)), max_size=3, unique=True)):
        keys = draw(st.lists(st.sampled_from(_FIELDS[section]), min_size=1, max_size=3))
        body[section] = {k: draw(_VALUES) for k in keys}
    if draw(st.integers(0, 9)) == 0:
        body[draw(_TEXT)] = draw(_VALUES)
    if draw(st.integers(0, 19)) == 0:
        return draw(_VALUES)  # not an object at all
    return body


def _dumps(value: object) -> bytes:
    """JSON as a hostile client writes it: NaN/Infinity constants, lone surrogates."""
    text = json.dumps(value, allow_nan=True, ensure_ascii=True)
    return text.encode("utf-8")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    from anatomap.service.testing import Server, seed_store

    data = tmp_path_factory.mktemp("props")
    seed_store(data, 0)
    srv = Server(data, ANATOMAP_MAX_QUEUE="100000").start()
    yield srv
    srv.stop()
    log = srv.log_path.read_text()
    assert "Traceback" not in log, log[log.index("Traceback") :][:3000]


@settings(max_examples=1500, deadline=None, suppress_health_check=list(HealthCheck))
@given(body=job_bodies())
def test_job_bodies_never_give_5xx(server, body) -> None:
    with server.client() as c:
        resp = c.post("/jobs", content=_dumps(body), headers={"Content-Type": "application/json"})
        assert resp.status_code < 500, (body, resp.status_code, resp.text[:300])
        data = resp.json()
        json.dumps(data, ensure_ascii=False).encode("utf-8")  # valid, encodable JSON
        if resp.status_code == 202:
            c.delete(f"/jobs/{data['id']}")
        elif resp.status_code == 422:
            assert isinstance(data["detail"], str) and data["detail"]
            assert math.isfinite(len(data["detail"]))


@settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    value=st.binary(min_size=0, max_size=40).filter(lambda b: b"\r" not in b and b"\n" not in b),
    header=st.sampled_from([b"Last-Event-ID", b"Content-Length", b"Authorization", b"Range"]),
    path=st.sampled_from([b"/jobs", b"/scenarios", b"/jobs/" + b"0" * 32 + b"/events"]),
    method=st.sampled_from([b"GET", b"POST", b"HEAD", b"OPTIONS", b"DELETE"]),
)
def test_raw_headers_never_give_5xx(server, value, header, path, method) -> None:
    request = method + b" " + path + b" HTTP/1.1\r\nHost: x\r\n" + header + b": " + value
    request += b"\r\nConnection: close\r\n\r\n"
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
        sock.sendall(request)
        sock.shutdown(socket.SHUT_WR)
        reply = sock.recv(64)
    assert not reply.startswith(b"HTTP/1.1 5"), (method, path, header, value, reply)
