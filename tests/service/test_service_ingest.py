"""Upload a LiTS-format phantom pair, ingest it in a worker, then plan on it."""

from __future__ import annotations

from anatomap.pipeline.phantoms import write_phantoms
from anatomap.service.testing import follow, submit, wait_state


def test_upload_ingest_then_sense(make_server, tmp_path) -> None:
    ((volume, segmentation),) = write_phantoms(tmp_path / "phantoms", 1, 4)
    server = make_server("ingest")
    with server.client() as c:
        files = {
            "volume": (volume.name, volume.read_bytes(), "application/octet-stream"),
            "segmentation": (segmentation.name, segmentation.read_bytes()),
        }
        resp = c.post("/scenarios", files=files)
        assert resp.status_code == 202, resp.text
        job = resp.json()
        assert job["kind"] == "ingest"
        events = follow(c, job["id"])
        assert events[-1]["data"]["state"] == "succeeded", events[-1]
        done = c.get(f"/jobs/{job['id']}").json()
        scenario_id = done["summary"]["scenario_id"]
        assert scenario_id.startswith("lits-0-")
        assert scenario_id in [s["id"] for s in c.get("/scenarios").json()["scenarios"]]
        assert c.get(f"/scenarios/{scenario_id}/surface.ply").status_code == 200
        assert not any((server.data_dir / "uploads").iterdir())

        sense = submit(c, scenario_id, stop={"max_iterations": 2})
        assert sense.status_code == 202, sense.text
        final = wait_state(c, sense.json()["id"], {"succeeded", "failed"}, timeout_s=120)
        assert final["state"] == "succeeded", final["error"]
        assert final["summary"]["iterations"] <= 2

        # A truncated volume: 422 with the pipeline's message, naming the client's file.
        truncated = {
            "volume": ("volume-9.nii", volume.read_bytes()[:100_000]),
            "segmentation": ("segmentation-9.nii", segmentation.read_bytes()),
        }
        bad = c.post("/scenarios", files=truncated)
        assert bad.status_code == 422
        assert "volume-9.nii" in bad.json()["detail"] and "truncated" in bad.json()["detail"]
        assert str(server.data_dir) not in bad.json()["detail"]


def test_ingest_failure_reports_the_pipeline_message(make_server, tmp_path) -> None:
    import nibabel as nib
    import numpy as np

    ((volume, segmentation),) = write_phantoms(tmp_path / "phantoms", 1, 5)
    seg = nib.load(segmentation)
    empty = tmp_path / "segmentation-7.nii"
    nib.save(nib.Nifti1Image(np.zeros(seg.shape, np.uint8), seg.affine, seg.header), empty)
    server = make_server("ingest-bad")
    with server.client() as c:
        files = {
            "volume": ("volume-7.nii", volume.read_bytes()),
            "segmentation": ("segmentation-7.nii", empty.read_bytes()),
        }
        resp = c.post("/scenarios", files=files)
        assert resp.status_code == 202, resp.text
        events = follow(c, resp.json()["id"])
        final = events[-1]["data"]
        assert final["state"] == "failed", final
        assert "segmentation-7.nii" in final["error"], final["error"]
        assert str(server.data_dir) not in final["error"]
        assert not any((server.data_dir / "uploads").iterdir())
