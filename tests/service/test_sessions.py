"""Planning sessions over REST, against a real server on 127.0.0.1 (tiny scenarios)."""

from __future__ import annotations

import contextlib
import io
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.stream_reader import StreamReader

from anatomap.cli.entrypoint import main as cli_main
from anatomap.client import AnatomapClient, ApiError
from anatomap.planner.episode import run_episode
from anatomap.planner.scenario import load_scenario, scenario_dir
from anatomap.planner.sensing.world import build_world
from anatomap.planner.testing import tiny_config, tiny_scenario
from anatomap.service.mcaplog import TOPICS
from anatomap.service.testing import TINY_CONFIG, Server, seed_store, sse

SET_TINY = ["--set", "map.hinges=9,9,6", "--set", "map.lattice_mm=4"]


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """One server for the tests that need no settings of their own (each server start
    warms a session process: a few seconds)."""
    data = tmp_path_factory.mktemp("shared") / "data"
    seed_store(data, 0)
    server = Server(data, ANATOMAP_WORKERS="1").start()
    try:
        yield server
    finally:
        server.stop()
        log = server.log_path.read_text()
        assert "Traceback" not in log, log[log.index("Traceback") :][:3000]


def _create(c: httpx.Client, **body: Any) -> httpx.Response:
    payload = {"scenario_id": "tiny-0-0", "method": "ours", "seed": 3, "config": TINY_CONFIG}
    payload.update(body)
    return c.post("/sessions", json=payload)


def _sense(world: Any, positions: Any, axes: Any) -> list[dict[str, Any]]:
    """Client-side sensing against the truth: the lattice points in each pose's cone."""
    apexes = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    pose, ids = world.lattice.cone_points(world.cone, apexes, np.asarray(axes).reshape(-1, 3))
    bounds = np.searchsorted(pose, np.arange(len(apexes) + 1))
    out = []
    for k in range(len(apexes)):
        got = ids[bounds[k] : bounds[k + 1]]
        out.append(
            {
                "index": k,
                "points_mm": world.query_points_mm[got].tolist(),
                "labels": world.query_labels[got].tolist(),
            }
        )
    return out


def test_robot_sim_through_a_server_equals_evaluate(shared: Server, tmp_path: Path) -> None:
    """The default suite's equivalence check: 1 layout × 1 start × ours (the full set is
    benchmarks/session_equivalence.py and the slow test below)."""
    server = shared
    store = server.data_dir / "scenarios"
    out = tmp_path / "eval"
    common = ["--methods", "ours", "--no-figures", "--no-progress", "--workers", "1"]
    evaluate = ["evaluate", "--store", str(store), "--starts", "1", "--out", str(out)]
    assert cli_main([*evaluate, *common, *SET_TINY]) == 0
    trial = json.loads((out / "results.json").read_text())["trials"][0]
    trial_out = tmp_path / "trial.json"
    args = ["robot-sim", "--server", server.url, "--store", str(store), "--scenario"]
    args += [trial["scenario"], "--method", "ours", "--start-vertex", str(trial["start"])]
    args += ["--seed", str(trial["seed"]), "--out", str(trial_out), *SET_TINY]
    assert cli_main(args) == 0
    got = json.loads(trial_out.read_text())
    assert got["path"] == trial["path"]
    assert math.isclose(got["arc_length_mm"], trial["arc_length_mm"], rel_tol=1e-6)
    assert got["reached"] == trial["reached"] and got["stop_reason"] == trial["stop_reason"]
    assert got["detection_curve"] == trial["detection_curve"]
    assert math.isclose(got["auprc"], trial["auprc"], rel_tol=1e-9)
    assert set(got) == set(trial)  # the results.json trial format


def test_session_api_end_to_end(shared: Server) -> None:
    server = shared
    scn = tiny_scenario(0)
    ref = run_episode(scn, "gain-lookahead", config=tiny_config(), start_vertex=40, seed=3)
    with server.client() as c:
        resp = _create(c, method="gain-lookahead", start_vertex=40)
        assert resp.status_code == 201, resp.text
        first = resp.json()
        sid = first["id"]
        seg = first["segment"]
        assert seg["vertices"][0] == 40 and len(seg["positions_mm"]) == sum(seg["steps"])
        assert np.allclose(np.asarray(seg["positions_m"]) * 1e3, seg["positions_mm"])
        assert first["done"] is False and first["summary"]["detection_fraction"] is not None
        seq, answers = 0, []
        while True:
            r = c.post(f"/sessions/{sid}/observations", json={"seq": seq, "simulate": True})
            assert r.status_code == 200, r.text
            answers.append(r.json())
            if r.json()["done"]:
                break
            seq += 1
        # a retry of an applied seq: the same answer, not applied twice
        again = c.post(f"/sessions/{sid}/observations", json={"seq": seq, "simulate": True})
        assert again.status_code == 200 and again.json() == answers[-1]
        other = c.post(f"/sessions/{sid}/observations", json={"seq": seq, "poses": []})
        assert other.status_code == 409 and other.json()["error"] == "SessionConflict"
        state = c.get(f"/sessions/{sid}").json()
        assert state["state"] == "done" and state["path"] == ref.path
        assert state["last_seq"] == seq
        result = c.get(f"/sessions/{sid}/result").json()
        assert result["path"] == ref.path
        assert math.isclose(result["arc_length_mm"], ref.arc_length_mm, rel_tol=1e-12)
        # the map, as JSON and as npz
        m = c.get(f"/sessions/{sid}/map").json()
        z = np.load(
            io.BytesIO(
                c.get(f"/sessions/{sid}/map", headers={"Accept": "application/x-npz"}).content
            )
        )
        assert np.array_equal(z["occupancy"], np.asarray(m["occupancy"]))
        assert set(z.files) >= {"query_points_mm", "occupancy", "std", "ei", "observed"}
        assert float(z["std"].max()) <= 0.5
        # events: state, one iteration per observation, done
        events = list(sse(c, f"/sessions/{sid}/events", timeout_s=30))
        kinds = [e["event"] for e in events]
        assert kinds[0] == "state" and kinds[-1] == "state"
        assert events[-1]["data"]["state"] == "done"
        assert kinds.count("iteration") == len(answers)
        rest = list(sse(c, f"/sessions/{sid}/events", last_event_id=events[1]["id"]))
        assert len(rest) == len(events) - 2
        # the MCAP log: the jobs' channels, read back with the mcap reader
        log = c.get(f"/sessions/{sid}/log.mcap")
        assert log.status_code == 200
        topics: dict[str, int] = {}
        channels: dict[int, str] = {}
        records = StreamReader(io.BytesIO(log.content), skip_magic=False).records
        with contextlib.suppress(EndOfFile):  # an open log has no summary section yet
            for record in records:
                name = type(record).__name__
                if name == "Channel":
                    channels[record.id] = record.topic
                elif name == "Message":
                    topic = channels[record.channel_id]
                    topics[topic] = topics.get(topic, 0) + 1
        assert set(channels.values()) == set(TOPICS)
        assert topics["/metrics"] == len(ref.records)
        # delete: gone, its stream ended
        assert c.delete(f"/sessions/{sid}").status_code == 200
        assert c.get(f"/sessions/{sid}").status_code == 404
        assert c.post(f"/sessions/{sid}/observations", json={"seq": 0}).status_code == 404
        assert c.get("/sessions/" + "0" * 32).json()["error"] == "SessionNotFound"
        assert c.get("/sessions/not-an-id").status_code == 422


def _valid(world: Any, seg: dict[str, Any], seq: int) -> dict[str, Any]:
    return {
        "seq": seq,
        "segment": seg["iteration"],
        "poses": _sense(world, seg["positions_mm"], seg["axes"]),
    }


def _malformed(world: Any, seg: dict[str, Any]) -> list[tuple[str, Any, int, str]]:
    """(case, body, status, the field the answer must name)."""
    good = _valid(world, seg, 0)
    p0 = good["poses"][0]
    box_max = world.scenario.anatomy.box_max_mm

    def with_pose0(**change: Any) -> dict[str, Any]:
        poses = [dict(p0, **change), *good["poses"][1:]]
        return {**good, "poses": poses}

    empty = [{"index": k, "points_mm": []} for k in range(len(good["poses"]) + 1)]
    reps = 60_000 // len(p0["points_mm"]) + 1  # beyond ANATOMAP_SESSION_MAX_POINTS
    nan_point = [[float("nan"), 0.0, 0.0], *p0["points_mm"][1:]]
    outside = [[float(box_max[0]) + 50.0, 0.0, 0.0], *p0["points_mm"][1:]]
    off = [[p0["points_mm"][0][0] + 1.7, *p0["points_mm"][0][1:]], *p0["points_mm"][1:]]
    return [
        ("NaN coordinate", with_pose0(points_mm=nan_point), 422, "poses.0.points_mm.0.0"),
        ("point outside the box", with_pose0(points_mm=outside), 422, "poses.0.points_mm.0"),
        ("point off the lattice", with_pose0(points_mm=off), 422, "poses.0.points_mm.0"),
        ("two coordinates", with_pose0(points_mm=[[1.0, 2.0]]), 422, "poses.0.points_mm.0"),
        ("labels too short", with_pose0(labels=p0["labels"][:-1]), 422, "poses.0"),
        (
            "label not a bool",
            with_pose0(labels=["yes"] * len(p0["labels"])),
            422,
            "poses.0.labels.0",
        ),
        (
            "probability above 1",
            with_pose0(labels=None, probabilities=[1.5] * len(p0["labels"])),
            422,
            "poses.0.probabilities.0",
        ),
        (
            "labels and probabilities",
            with_pose0(probabilities=[0.0] * len(p0["labels"])),
            422,
            "poses.0",
        ),
        ("poses out of order", {**good, "poses": good["poses"][::-1]}, 422, "poses.0.index"),
        ("more poses than the segment", {**good, "poses": empty}, 422, "poses"),
        (
            "too many points",
            with_pose0(points_mm=p0["points_mm"] * reps, labels=p0["labels"] * reps),
            422,
            "poses",
        ),
        ("unknown key", {**good, "speed": 3}, 422, "speed"),
        (
            "lattice id out of range",
            with_pose0(points_mm=[], lattice_ids=[10**7], labels=[True]),
            422,
            "poses.0.lattice_ids.0",
        ),
        (
            "points and lattice ids",
            with_pose0(lattice_ids=[0] * len(p0["labels"])),
            422,
            "poses.0",
        ),
        ("seq missing", {k: v for k, v in good.items() if k != "seq"}, 422, "seq"),
        ("seq a string", {**good, "seq": "1"}, 422, "seq"),
        ("nothing reported", {"seq": 0}, 422, "poses"),
        ("simulate with poses", {**good, "simulate": True}, 422, "simulate"),
        (
            "deviation far away",
            {**good, "deviation": {"position_mm": [900.0, 900.0, 900.0]}},
            422,
            "deviation.position_mm",
        ),
        ("not JSON", b"{'seq': 0", 422, "body"),
        ("stale segment", {**good, "segment": seg["iteration"] + 5}, 409, "segment"),
    ]


def test_malformed_observations_are_refused_and_change_nothing(make_server) -> None:
    server = make_server(
        ANATOMAP_SESSION_MAX_POINTS="60000", ANATOMAP_MAX_BODY_BYTES=str(16 * 1024 * 1024)
    )
    scn = load_scenario(scenario_dir(server.data_dir / "scenarios", "tiny-0-0"))
    world = build_world(scn, tiny_config())
    with server.client() as c:
        a = _create(c, start_vertex=7).json()
        b = _create(c, start_vertex=7).json()
        seg = a["segment"]
        assert seg == b["segment"]
        before = c.get(f"/sessions/{a['id']}").json()
        for case, body, status, field in _malformed(world, seg):
            content = body if isinstance(body, bytes) else json.dumps(body).encode()
            r = c.post(
                f"/sessions/{a['id']}/observations",
                content=content,
                headers={"Content-Type": "application/json"},
            )
            assert r.status_code == status, (case, r.status_code, r.text[:300])
            doc = r.json()
            assert doc["detail"].startswith(field) or field in doc["detail"], (case, doc)
            if status == 422:
                assert any(e["field"].startswith(field) for e in doc["errors"]), (case, doc)
            assert c.get(f"/sessions/{a['id']}").json() == before, case
        # a valid report now gives what the untouched twin gives (the twin reports the
        # same points by their lattice ids)
        got_a = c.post(f"/sessions/{a['id']}/observations", json=_valid(world, seg, 0)).json()
        by_id = _valid(world, seg, 0)
        index = {tuple(q): i for i, q in enumerate(world.query_points_mm.tolist())}
        for pose in by_id["poses"]:
            pose["lattice_ids"] = [index[tuple(q)] for q in pose.pop("points_mm")]
        got_b = c.post(f"/sessions/{b['id']}/observations", json=by_id).json()
        got_a.pop("id"), got_b.pop("id")
        assert got_a == got_b and got_a["segment"]["iteration"] == seg["iteration"] + 1


def test_create_validation(shared: Server) -> None:
    server = shared
    before = set((server.data_dir / "sessions").iterdir())
    with server.client() as c:
        cases = [
            ({"scenario_id": "nope"}, 404, None),
            ({"method": "teleport"}, 422, None),
            ({"start_vertex": 10**6}, 422, None),
            ({"config": {"map": {"hinges": [500, 9, 6]}}}, 422, "config.map.hinges.0"),
            ({"config": {"stop": {"max_iterations": 99999}}}, 422, "config.stop.max_iterations"),
            ({"start_position_mm": [0.0, float("inf"), 0.0]}, 422, None),
            (
                {
                    "workspace": {
                        "positions_mm": [[0, 0, 0]] * 2,
                        "normals": [[0, 0, 1]] * 2,
                        "edges": [[0, 1]],
                    }
                },
                422,
                None,
            ),
        ]
        for change, status, field in cases:
            body = {"scenario_id": "tiny-0-0", "config": TINY_CONFIG, **change}
            r = c.post(
                "/sessions", content=json.dumps(body), headers={"Content-Type": "application/json"}
            )
            assert r.status_code == status, (change, r.text[:300])
            if field:
                assert field in r.json()["detail"], r.json()
        assert set((server.data_dir / "sessions").iterdir()) == before  # nothing written


def test_deviation_and_inline_workspace(shared: Server) -> None:
    """A probe that leaves the plan, and a session on an inline workspace (no truth)."""
    server = shared
    scn = tiny_scenario(0)
    world = build_world(scn, tiny_config())
    with AnatomapClient(server.url) as api:
        s = api.create_session("tiny-0-0", seed=3, start_vertex=7, config=TINY_CONFIG)
        seg = s.segment
        assert seg is not None
        # visited the first 2 poses, then was pushed to vertex 300
        poses = _sense(world, seg.positions_mm[:2], seg.axes[:2])
        target = world.positions_mm[300] + [0.3, 0.0, 0.0]
        there = _sense(world, [world.positions_mm[300]], [world.normals[300]])[0]
        deviation = {
            "position_mm": target.tolist(),
            **{k: there[k] for k in ("points_mm", "labels")},
        }
        step = s.observe(
            [{k: p[k] for k in ("points_mm", "labels")} for p in poses], deviation=deviation
        )
        assert step.segment is not None and step.segment.vertices[0] == 300
        state = s.state()
        assert state["path"][-1] == 300
        walked = float(
            np.linalg.norm(np.asarray(seg.positions_mm[1]) - np.asarray(seg.positions_mm[0]))
        )
        assert step.summary["arc_length_mm"] > walked
        # inline: the workspace's poses, normals and edges plus the anatomy box
        ws = scn.workspace
        box = [scn.anatomy.box_min_mm.tolist(), scn.anatomy.box_max_mm.tolist()]
        inline = {
            "positions_mm": ws.positions_mm.tolist(),
            "normals": ws.normals.tolist(),
            "edges": ws.edges.tolist(),
        }
        with pytest.raises(ApiError) as err:
            api.create_session(workspace=inline, anatomy_box_mm=box, config=TINY_CONFIG)
        assert err.value.status == 422 and "stop.rule" in err.value.detail
        cfg = {**TINY_CONFIG, "stop": {"rule": "map"}}
        s2 = api.create_session(workspace=inline, anatomy_box_mm=box, start_vertex=7, config=cfg)
        assert s2.step.summary["detection_fraction"] is None and s2.segment is not None
        with pytest.raises(ApiError) as err:
            s2.simulate()
        assert err.value.status == 422 and err.value.fields == ["simulate"]
        seg2 = s2.segment
        inline_world = build_world(scn, tiny_config())  # same lattice geometry on this box
        reported = _sense(inline_world, seg2.positions_mm, seg2.axes)
        step2 = s2.observe([{k: p[k] for k in ("points_mm", "labels")} for p in reported])
        assert step2.summary["observed_points"] > 0
        assert step2.summary["iteration"] == 2
        with pytest.raises(ApiError) as err:
            s2.result()
        assert err.value.status == 409


def test_session_routes_need_a_token(make_server) -> None:
    server = make_server("tokens", ANATOMAP_API_TOKENS="s3cret")
    anon = httpx.Client(base_url=server.url, timeout=10)
    sid = "0" * 32
    routes = [
        ("POST", "/sessions"),
        ("POST", f"/sessions/{sid}/observations"),
        ("GET", f"/sessions/{sid}"),
        ("GET", f"/sessions/{sid}/map"),
        ("GET", f"/sessions/{sid}/result"),
        ("GET", f"/sessions/{sid}/events"),
        ("GET", f"/sessions/{sid}/log.mcap"),
        ("DELETE", f"/sessions/{sid}"),
    ]
    with server.client("s3cret") as ok:
        paths = ok.get("/openapi.json").json()["paths"]
        documented = {
            (m.upper(), p.replace("{session_id}", sid))
            for p, ops in paths.items()
            if p.startswith("/sessions")
            for m in ops
        }
        assert documented == set(routes)
        created = _create(ok, start_vertex=7)
        assert created.status_code == 201
        real = created.json()["id"]
    for method, path in routes + [(m, p.replace(sid, real)) for m, p in routes]:
        for headers in ({}, {"Authorization": "Bearer wrong"}):
            r = anon.request(method, path, headers=headers, json={"seq": 0, "simulate": True})
            assert r.status_code == 401, (method, path, r.status_code)
    anon.close()


@pytest.mark.slow
def test_robot_sim_equals_evaluate_at_paper_scale(load_benchmark) -> None:
    """The full equivalence set: 3 synthetic layouts and 2 ingested phantoms × 2 starts,
    ours and gain-lookahead, paper-scale config (benchmarks/session_equivalence.py)."""
    module = load_benchmark("session_equivalence")
    assert module.main(["--methods", "ours,gain-lookahead"]) == 0


def test_reported_probabilities_reach_the_map_as_soft_labels(shared: Server) -> None:
    """A report's tumor probabilities are the looks' readings: 0/1 probabilities give
    the map of the same labels, softened ones a different map (issue 11's soft labels),
    and nothing a client reports changes what a simulated step reads (the truth)."""
    world = build_world(tiny_scenario(0), tiny_config())
    maps = []
    with shared.client() as c:
        for kind in ("labels", "hard", "soft"):
            first = _create(c, start_vertex=12).json()
            body = _valid(world, first["segment"], 0)
            for pose in body["poses"]:
                labels = np.asarray(pose.pop("labels"), dtype=np.float64)
                if kind == "labels":
                    pose["labels"] = [bool(x) for x in labels]
                else:
                    soft = 0.05 + 0.9 * labels if kind == "soft" else labels
                    pose["probabilities"] = soft.tolist()
            r = c.post(f"/sessions/{first['id']}/observations", json=body)
            assert r.status_code == 200, r.text
            # a simulated step afterwards: the same in all three sessions' worlds
            r = c.post(f"/sessions/{first['id']}/observations", json={"seq": 1, "simulate": True})
            assert r.status_code == 200, r.text
            maps.append(np.asarray(c.get(f"/sessions/{first['id']}/map").json()["occupancy"]))
    assert np.array_equal(maps[0], maps[1])
    assert not np.allclose(maps[0], maps[2])
