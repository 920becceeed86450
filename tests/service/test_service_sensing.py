"""Issue 11 over REST: a job with a CT prior and a noisy sensor, its MCAP read back."""

from __future__ import annotations

import io

import numpy as np
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from mcap.reader import make_reader

from anatomap.service.mcaplog import TOPICS
from anatomap.service.testing import TINY_CONFIG, follow, submit

NOISE = {"miss_rate_surface": 0.05, "miss_rate_deep": 0.3, "false_positive_rate": 0.02}


def _values(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    cloud = PointCloud.FromString(data)
    assert cloud.frame_id == "world" and cloud.point_stride == 16
    block = np.frombuffer(cloud.data, dtype="<f4").reshape(-1, 4)
    return block[:, :3], block[:, 3]


def test_job_with_a_ct_prior_and_a_noisy_sensor(make_server) -> None:
    server = make_server()
    with server.client() as c:
        bad = submit(c, "tiny-0-0", prior={"source": "ct", "registration_sigma_mm": -1})
        assert bad.status_code == 422 and "prior.registration_sigma_mm" in bad.text
        sensor = {**TINY_CONFIG.get("sensor", {}), **NOISE}
        resp = submit(
            c,
            "tiny-0-0",
            method="gain-rate",
            seed=5,
            prior={"source": "ct", "registration_sigma_mm": 3.0, "false_lesions": 1},
            sensor=sensor,
        )
        assert resp.status_code == 202, resp.text
        job_id = resp.json()["id"]
        events = follow(c, job_id)
        assert [e["data"]["state"] for e in events if e["event"] == "state"][-1] == "succeeded"

        result = c.get(f"/jobs/{job_id}/result").json()
        assert result["config"]["prior"]["source"] == "ct"
        assert result["config"]["prior"]["false_lesions"] == 1
        assert result["config"]["sensor"]["miss_rate_deep"] == 0.3
        assert result["lesions"] and all(x["prior_shown"] is not None for x in result["lesions"])
        job = c.get(f"/jobs/{job_id}").json()
        assert job["summary"]["lesions"] == len(result["lesions"])

        log = c.get(f"/jobs/{job_id}/log.mcap")
        assert log.status_code == 200
        reader = make_reader(io.BytesIO(log.content))
        summary = reader.get_summary()
        assert summary is not None
        assert {ch.topic for ch in summary.channels.values()} == set(TOPICS)
        counts = {
            ch.topic: summary.statistics.channel_message_counts.get(ch.id, 0)
            for ch in summary.channels.values()
        }
        assert counts["/map/prior"] == 1
        assert counts["/sensor/readings"] >= 1
        # The CT lesion register, each iteration: where a listed lesion not yet found
        # could be (probabilities in (0, 1]; it shrinks as the probe rules places out).
        assert counts["/map/ct_lesions"] == counts["/metrics"] >= 1
        sizes = []
        for _, _, message in reader.iter_messages(topics=["/map/ct_lesions"]):
            _, prob = _values(message.data)
            assert np.all((prob > 0) & (prob <= 1))
            sizes.append(len(prob))
        assert sizes[0] > 0 and sizes[-1] <= sizes[0]
        for _, _, message in reader.iter_messages(topics=["/map/prior"]):
            points, prob = _values(message.data)
            assert len(points) > 0 and np.all((prob > 0) & (prob <= 1))
        soft = []
        for _, _, message in reader.iter_messages(topics=["/sensor/readings"]):
            _, reading = _values(message.data)
            assert np.all((reading >= 0) & (reading <= 1))
            soft.append(reading)
        # The noisy sensor's readings are probabilities, not the truth's 0/1.
        values = np.concatenate(soft)
        assert np.mean((values > 0) & (values < 1)) > 0.9


def test_job_without_a_prior_logs_no_prior(make_server) -> None:
    server = make_server()
    with server.client() as c:
        resp = submit(c, "tiny-0-0", seed=2)
        job_id = resp.json()["id"]
        follow(c, job_id)
        log = c.get(f"/jobs/{job_id}/log.mcap")
        summary = make_reader(io.BytesIO(log.content)).get_summary()
        assert summary is not None
        counts = {
            ch.topic: summary.statistics.channel_message_counts.get(ch.id, 0)
            for ch in summary.channels.values()
        }
        assert counts["/map/prior"] == 0
        assert counts["/map/ct_lesions"] == 0
        # Noiseless readings are the truth: 0 or 1.
        for _, _, m in make_reader(io.BytesIO(log.content)).iter_messages(
            topics=["/sensor/readings"]
        ):
            _, reading = _values(m.data)
            assert set(np.unique(reading)) <= {0.0, 1.0}
