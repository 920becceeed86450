"""The REST job model is the episode config schema: documented in /openapi.json with
every field's type, default and bounds, validated strictly over HTTP (422 naming the
field, safe for any input), and stored in full with the job."""

from __future__ import annotations

import json
from typing import Any

import pytest

from anatomap.planner.config import EpisodeConfig
from anatomap.service.testing import TINY_CONFIG, Server, seed_store, submit, wait_state

SECTIONS = ("sensor", "map", "planner", "stop", "methods", "prior")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data = tmp_path_factory.mktemp("config")
    seed_store(data)
    server = Server(data, ANATOMAP_WORKERS="1")
    yield server.start()
    server.stop()
    log = server.log_path.read_text() if server.log_path.exists() else ""
    assert "Traceback" not in log, log[log.index("Traceback") :][:3000]


def _resolve(doc: dict[str, Any], schema: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in schema:
        schema = doc["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]]
    return schema


def _field(doc: dict[str, Any], path: str) -> dict[str, Any]:
    """The schema of ``map.hinges`` / ``methods.gain_rate.replan_mm`` in JobCreate."""
    schema = doc["components"]["schemas"]["JobCreate"]
    for part in path.split("."):
        schema = _resolve(doc, _resolve(doc, schema)["properties"][part])
    return schema


def _number(schema: dict[str, Any]) -> dict[str, Any]:
    """The non-null branch of an Optional field."""
    for branch in schema.get("anyOf", [schema]):
        if branch.get("type") != "null":
            return branch
    raise AssertionError(schema)


def test_openapi_documents_every_config_field(server) -> None:
    with server.client() as c:
        doc = c.get("/openapi.json").json()
    body = doc["paths"]["/jobs"]["post"]["requestBody"]["content"]["application/json"]
    assert body["schema"]["$ref"].endswith("/JobCreate")
    defaults = EpisodeConfig().to_dict()
    for section in SECTIONS:
        schema = _field(doc, section)
        assert schema.get("additionalProperties") is False, section
        subsections = defaults[section]
        if section == "methods":
            assert set(schema["properties"]) == set(subsections)
            pairs = [(f"methods.{m}", v) for m, v in subsections.items()]
        else:
            pairs = [(section, subsections)]
        for prefix, fields in pairs:
            sub = _field(doc, prefix)
            assert set(sub["properties"]) == set(fields), prefix
            for name, default in fields.items():
                prop = sub["properties"][name]
                assert prop.get("default") == default, f"{prefix}.{name}"
                assert "type" in prop or "anyOf" in prop or "enum" in prop, f"{prefix}.{name}"
                assert prop.get("description"), f"{prefix}.{name}"

    lattice = _field(doc, "map.lattice_mm")
    assert (lattice["type"], lattice["minimum"], lattice["maximum"]) == ("number", 1.0, 50.0)
    iterations = _field(doc, "stop.max_iterations")
    assert (iterations["type"], iterations["minimum"], iterations["maximum"]) == (
        "integer",
        1,
        5000,
    )
    hinges = _field(doc, "map.hinges")
    assert hinges["type"] == "array" and hinges["minItems"] == hinges["maxItems"] == 3
    for item in hinges["prefixItems"]:
        assert (item["type"], item["minimum"], item["maximum"]) == ("integer", 2, 64)
    lam = _field(doc, "planner.lam")
    assert (lam["type"], lam["minimum"], lam["default"]) == ("number", 0.0, 7000.0)
    assert _field(doc, "sensor.depth_mm")["minimum"] == 1.0
    assert _field(doc, "map.repeat_observations")["type"] == "boolean"
    assert set(_field(doc, "stop.rule")["enum"]) == {"oracle", "map"}
    replan = _field(doc, "methods.gain_rate.replan_mm")
    assert (replan["exclusiveMinimum"], replan["default"]) == (0.0, 30.0)
    chunk = _field(doc, "methods.boustrophedon.replan_mm")
    assert chunk.get("default") is None and _number(chunk)["exclusiveMinimum"] == 0.0
    error = doc["paths"]["/jobs"]["post"]["responses"]["422"]["content"]["application/json"]
    assert error["schema"]["$ref"].endswith("/ErrorBody")


@pytest.mark.parametrize(
    ("config", "field", "words"),
    [
        ({"map": {"repeat_observations": "False"}}, "map.repeat_observations", "boolean"),
        ({"map": {"repeat_observations": 0}}, "map.repeat_observations", "boolean"),
        ({"map": {"hinges": [500, 500, 500]}}, "map.hinges.0", "less than or equal to 64"),
        ({"map": {"hinges": [64, 64, 64]}}, "map.hinges", "262144 hinges"),
        ({"map": {"hinges": [9, 9]}}, "map.hinges.2", "Field required"),
        ({"map": {"hinges": [9, 9.5, 6]}}, "map.hinges.1", "integer"),
        ({"map": {"hinges": "9,9,6"}}, "map.hinges", ""),
        ({"map": {"update": "fast"}}, "map.update", "'coupled' or 'diagonal'"),
        ({"planner": {"lam": True}}, "planner.lam", "number"),
        ({"planner": {"lam": "7000"}}, "planner.lam", "number"),
        ({"planner": {"lam": -1}}, "planner.lam", "greater than or equal to 0"),
        ({"stop": {"max_iterations": True}}, "stop.max_iterations", "integer"),
        ({"stop": {"max_iterations": 2.0}}, "stop.max_iterations", "integer"),
        ({"stop": {"max_iterations": 5001}}, "stop.max_iterations", "5000"),
        ({"map": {"nonsense": 1}}, "map.nonsense", "unknown key; allowed: hinges,"),
        ({"mapp": {"hinges": [9, 9, 6]}}, "mapp", "unknown field; allowed: scenario_id,"),
        ({"config": {"map": {}}}, "config", "unknown field"),
        ({"methods": {"gain_rat": {}}}, "methods.gain_rat", "allowed: oracle, boustrophedon"),
        ({"methods": {"gain_rate": {"replan_mm": 0}}}, "methods.gain_rate.replan_mm", "than 0"),
        ({"methods": {"gain_rate": {"path_cost": 1}}}, "methods.gain_rate.path_cost", ""),
        ({"methods": {"boustrophedon": {"replan_mm": -5}}}, "methods.boustrophedon.replan_mm", ""),
    ],
)
def test_invalid_config_is_422_naming_the_field(server, config, field, words) -> None:
    before = len(list((server.data_dir / "jobs").iterdir()))
    with server.client() as c:
        resp = submit(c, "tiny-0-0", **config)
    assert resp.status_code == 422, resp.text
    body = resp.json()
    assert body["error"] == "RequestValidationError"
    assert body["detail"].startswith(f"{field}: ") or f"; {field}: " in body["detail"], body
    assert words in body["detail"], body
    assert field in [e["field"] for e in body["errors"]], body
    assert all(set(e) == {"loc", "field", "type", "msg"} for e in body["errors"])
    assert len(list((server.data_dir / "jobs").iterdir())) == before


@pytest.mark.parametrize(
    ("raw", "field"),
    [
        ('"planner": {"lam": NaN}', "planner.lam"),
        ('"planner": {"lam": Infinity}', "planner.lam"),
        ('"planner": {"lam": 1e400}', "planner.lam"),
        ('"sensor": {"depth_mm": -Infinity}', "sensor.depth_mm"),
        ('"seed": NaN', "seed"),
        ('"start_vertex": Infinity', "start_vertex"),
        ('"map": {"hinges": [NaN, 9, 6]}', "map.hinges.0"),
        ('"stop": {"rule": "\\ud800"}', "stop.rule"),
        ('"method": "\\udfff"', "method"),
        ('"map": {"\\ud800": 1}', "map"),
        ('"\\ud800x": 1', "body"),
        ('"map": {"' + "k" * 100_000 + '": 1}', "map.kkkk"),
        ('"stop": {"rule": "' + "x" * 100_000 + '"}', "stop.rule"),
        # beyond Python's 4300-digit int parsing limit: the body is not JSON to it (400)
        ('"planner": {"lam": 1' + "0" * 5000 + "}", None),
        ('"planner": {"lam": 1' + "0" * 400 + "}", "planner.lam"),
    ],
)
def test_422_is_safe_for_any_input(server, raw, field) -> None:
    """NaN, ±Infinity, lone surrogates, huge strings, keys or integers: a 422 naming the
    field, strict UTF-8 JSON, nothing echoed raw (and no traceback in the server log)."""
    text = '{"scenario_id": "tiny-0-0", ' + raw + "}"
    with server.client() as c:
        resp = c.post(
            "/jobs",
            content=text.encode("utf-8", "surrogatepass"),
            headers={"content-type": "application/json"},
        )
    assert resp.status_code == (422 if field else 400), resp.text[:500]
    body = json.loads(resp.content.decode("utf-8"))  # strict UTF-8: no lone surrogates
    assert body["detail"].startswith(field or "There was an error parsing"), body["detail"][:300]
    assert len(resp.content) < 5000, len(resp.content)


def test_json_forms_are_accepted_and_the_full_config_is_stored(server) -> None:
    """FastAPI validates parsed JSON: a list for the hinge tuple and an int for a float
    field are fine; the job stores the whole validated config (defaults filled in)."""
    config = {
        "map": {"hinges": [9, 9, 6], "repeat_observations": False},
        "planner": {"lam": 7000, "replan_mm": 50},
        "stop": {"max_iterations": 2, "rule": "oracle"},
        "methods": {"gain_rate": {"replan_mm": 15}},
    }
    with server.client() as c:
        resp = submit(c, "tiny-0-0", **config)
        assert resp.status_code == 202, resp.text
        stored = resp.json()["params"]["config"]
        c.delete(f"/jobs/{resp.json()['id']}")
    expected = EpisodeConfig.from_dict(config).to_dict()
    assert stored == expected
    assert set(stored) == set(SECTIONS)
    assert stored["planner"]["lam"] == 7000.0 and stored["map"]["hinges"] == [9, 9, 6]
    assert stored["map"]["repeat_observations"] is False
    assert stored["sensor"] == EpisodeConfig().to_dict()["sensor"]


def test_method_tunables_reach_the_job_and_its_result(server) -> None:
    replan = 15.0
    config = {
        "stop": {"max_iterations": 3},
        "methods": {"gain_rate": {"replan_mm": replan, "candidates": 8}},
    }
    with server.client() as c:
        resp = submit(c, "tiny-0-0", method="gain-rate", seed=1, **config)
        assert resp.status_code == 202, resp.text
        job_id = resp.json()["id"]
        job = wait_state(c, job_id, {"succeeded", "failed", "cancelled"}, timeout_s=180)
        assert job["state"] == "succeeded", job
        assert job["params"]["method"] == "gain-rate"
        gain_rate = job["params"]["config"]["methods"]["gain_rate"]
        assert gain_rate["replan_mm"] == replan and gain_rate["candidates"] == 8
        result = c.get(f"/jobs/{job_id}/result").json()
    assert result["config"]["methods"]["gain_rate"]["replan_mm"] == replan
    assert result["config"] == job["params"]["config"]
    assert result["config"]["map"]["hinges"] == TINY_CONFIG["map"]["hinges"]
