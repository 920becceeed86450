"""End to end against a real server process: submit, follow SSE, result, MCAP."""

from __future__ import annotations

import io
import json

import httpx
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from mcap.reader import make_reader
from mcap.records import Channel, Footer, Message, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from anatomap.service.mcaplog import TOPICS
from anatomap.service.testing import follow, sse, submit, wait_state

#: A long job: the paper's per-look evidence (the default per-point model can reach a
#: 100 % target on the tiny scenario within a few iterations).
PER_LOOK_MAP = {"hinges": [9, 9, 6], "lattice_mm": 4.0, "evidence": "per-look"}


def test_job_end_to_end(make_server) -> None:
    server = make_server()
    with server.client() as c:
        assert c.get("/health").json()["status"] == "ok"
        ids = [s["id"] for s in c.get("/scenarios").json()["scenarios"]]
        assert "tiny-0-0" in ids
        assert c.get("/scenarios/tiny-0-0").json()["counts"]["vertices"] == 625
        ply = c.get("/scenarios/tiny-0-0/surface.ply")
        assert ply.status_code == 200 and ply.content.startswith(b"ply")

        resp = submit(c, "tiny-0-0", seed=3)
        assert resp.status_code == 202, resp.text
        job_id = resp.json()["id"]
        assert resp.json()["state"] in ("queued", "running")

        events = follow(c, job_id)
        states = [e["data"]["state"] for e in events if e["event"] == "state"]
        assert states[0] == "queued" and "running" in states and states[-1] == "succeeded"
        iterations = [e["data"] for e in events if e["event"] == "iteration"]
        assert [it["iteration"] for it in iterations] == list(range(1, len(iterations) + 1))
        for it in iterations:
            assert {"arc_length_mm", "detection_fraction", "max_ei", "segment"} <= set(it)
        ids_seen = [int(e["id"]) for e in events]
        assert ids_seen == list(range(len(events)))

        job = c.get(f"/jobs/{job_id}").json()
        assert job["state"] == "succeeded"
        assert job["progress"]["iteration"] == len(iterations)
        assert job["summary"]["iterations"] == len(iterations)
        assert job["timings"]["run_s"] > 0

        result = c.get(f"/jobs/{job_id}/result").json()
        assert result["iterations"] == len(iterations) == len(result["records"])
        assert result["seed"] == 3 and 0.0 <= result["auprc"] <= 1.0
        assert len(result["path"]) >= 2

        # Resume after event 2: exactly the rest, replayed from the finished log.
        rest = list(sse(c, f"/jobs/{job_id}/events", last_event_id="2"))
        assert [int(e["id"]) for e in rest] == list(range(3, len(events)))

        log = c.get(f"/jobs/{job_id}/log.mcap")
        assert log.status_code == 200
        reader = make_reader(io.BytesIO(log.content))
        summary = reader.get_summary()
        assert summary is not None
        by_topic = {ch.topic: ch for ch in summary.channels.values()}
        assert set(by_topic) == set(TOPICS)
        for topic, schema_name in TOPICS.items():
            assert summary.schemas[by_topic[topic].schema_id].name == schema_name
        counts = {
            ch.topic: summary.statistics.channel_message_counts.get(ch.id, 0)
            for ch in summary.channels.values()
        }
        n = result["iterations"]
        assert counts["/map/occupancy"] == counts["/map/ei"] == counts["/metrics"] == n
        assert counts["/probe/pose"] == counts["/scene/path"] == n
        assert counts["/scene/liver"] == counts["/scene/tumors"] == 1
        for _, _, message in reader.iter_messages(topics=["/map/occupancy"]):
            cloud = PointCloud.FromString(message.data)
            assert cloud.frame_id == "world" and cloud.point_stride == 16
            assert len(cloud.data) % 16 == 0 and len(cloud.data) > 0
            break
        # Every protobuf message decodes with the schema stored in the file itself.
        decoding = make_reader(io.BytesIO(log.content), decoder_factories=[DecoderFactory()])
        frames = set()
        protobuf_topics = [t for t, s in TOPICS.items() if s.startswith("foxglove.")]
        for _, channel, _, decoded in decoding.iter_decoded_messages(topics=protobuf_topics):
            if channel.topic.startswith("/scene/"):
                frames |= {e.frame_id for e in decoded.entities}
            else:
                frames.add(decoded.frame_id)
        assert frames == {"world"}
        metrics = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/metrics"])]
        assert [m["iteration"] for m in metrics] == list(range(1, n + 1))

        # Range requests on the finished log.
        part = c.get(f"/jobs/{job_id}/log.mcap", headers={"Range": "bytes=0-99"})
        assert part.status_code == 206 and part.content == log.content[:100]

        assert c.delete(f"/jobs/{job_id}").status_code == 409
        listed = c.get("/jobs", params={"state": "succeeded"}).json()["jobs"]
        assert job_id in [j["id"] for j in listed]


def _records(data: bytes) -> list[object]:
    records = []
    try:
        for record in StreamReader(io.BytesIO(data), skip_magic=False).records:
            records.append(record)
    except Exception:  # a partial file ends mid-stream: stop at EOF
        pass
    return records


def test_live_log_and_cancel(make_server) -> None:
    server = make_server()
    with server.client() as c:
        resp = submit(
            c,
            "tiny-0-0",
            stop={"detection_target": 1.0, "max_iterations": 400, "max_length_mm": 100000.0},
            map=PER_LOOK_MAP,
            seed=1,
        )
        job_id = resp.json()["id"]
        stream = sse(c, f"/jobs/{job_id}/events")
        for event in stream:
            if event["event"] == "iteration" and event["data"]["iteration"] >= 2:
                break
        # Running: the log so far, on record boundaries, readable with the stream reader.
        partial = c.get(f"/jobs/{job_id}/log.mcap")
        assert partial.status_code == 200
        records = _records(partial.content)
        schemas = {r.name for r in records if isinstance(r, Schema)}
        assert {"foxglove.SceneUpdate", "foxglove.PoseInFrame", "foxglove.PointCloud"} <= schemas
        assert {r.topic for r in records if isinstance(r, Channel)} == set(TOPICS)
        assert any(isinstance(r, Message) for r in records)
        assert not any(isinstance(r, Footer) for r in records)
        assert wait_state(c, job_id, {"running"})["state"] == "running"

        # follow=true keeps streaming until the run ends; cancel meanwhile.
        with c.stream("GET", f"/jobs/{job_id}/log.mcap", params={"follow": "true"}) as live:
            chunks = live.iter_bytes()
            first = next(chunks)
            cancel = c.delete(f"/jobs/{job_id}")
            assert cancel.status_code == 202 and cancel.json()["cancel_requested"]
            whole = first + b"".join(chunks)
        final = wait_state(c, job_id, {"cancelled", "failed", "succeeded"}, timeout_s=30)
        assert final["state"] == "cancelled", final
        assert any(isinstance(r, Footer) for r in _records(whole))
        rest = [e for e in stream]
        assert rest[-1]["data"]["state"] == "cancelled"
        log = c.get(f"/jobs/{job_id}/log.mcap")
        assert log.status_code == 200 and log.content == whole
        assert c.get(f"/jobs/{job_id}/result").status_code == 409


def test_queued_job_cancels_at_once(make_server) -> None:
    server = make_server(ANATOMAP_WORKERS="1")
    with server.client() as c:
        long = submit(
            c,
            "tiny-0-0",
            stop={"detection_target": 1.0, "max_iterations": 400, "max_length_mm": 100000.0},
            map=PER_LOOK_MAP,
        ).json()["id"]
        queued = submit(c, "tiny-0-0").json()["id"]
        resp = c.delete(f"/jobs/{queued}")
        assert resp.status_code == 200 and resp.json()["state"] == "cancelled"
        events = follow(c, queued)
        assert events[-1]["data"]["state"] == "cancelled"
        assert c.get(f"/jobs/{queued}/log.mcap").status_code == 404
        c.delete(f"/jobs/{long}")
        wait_state(c, long, {"cancelled"}, timeout_s=30)
        assert isinstance(c, httpx.Client)
