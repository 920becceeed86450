"""Fast checks of the service's building blocks (no server)."""

from __future__ import annotations

import numpy as np
import pytest

from anatomap.service.eventlog import EventTail, append_event, read_events, repair
from anatomap.service.jobstore import JobStore, QueueFull
from anatomap.service.mcaplog import quaternion_x_to
from anatomap.service.settings import Settings


def test_event_log_ignores_and_repairs_a_torn_line(tmp_path) -> None:
    path = tmp_path / "events.jsonl"
    append_event(path, {"type": "state", "state": "queued"})
    append_event(path, {"type": "iteration", "iteration": 1})
    with open(path, "ab") as f:
        f.write(b'{"type": "iter')  # a crash mid-write
    assert [e["type"] for _, e in read_events(path)] == ["state", "iteration"]
    repair(path)
    append_event(path, {"type": "state", "state": "succeeded"})
    tail = EventTail(path, after=0)
    events = tail.poll()
    assert [i for i, _ in events] == [1, 2] and tail.finished
    assert tail.poll() == []


def test_job_store_queue_limit_and_claim_order(tmp_path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite3")
    ids = [store.new_id() for _ in range(3)]
    for job_id in ids[:2]:
        store.create(job_id, "sense", {"n": 1}, max_queue=2)
    with pytest.raises(QueueFull):
        store.create(ids[2], "sense", {}, max_queue=2)
    first = store.claim_next()
    assert first is not None and first.id == ids[0] and first.attempts == 1
    assert store.cancel_queued(ids[1]) and not store.cancel_queued(ids[0])
    assert store.claim_next() is None
    store.requeue(ids[0], refund_attempt=True)
    again = store.claim_next()
    assert again is not None and again.attempts == 1
    assert store.finish(ids[0], "succeeded", summary={"ok": True})
    assert not store.finish(ids[0], "failed")
    job = store.get(ids[0])
    assert job is not None and job.state == "succeeded" and job.summary == {"ok": True}


@pytest.mark.parametrize("d", [(1, 0, 0), (0, 1, 0), (0, 0, -1), (-1, 0, 0), (0.3, -0.5, 0.8)])
def test_quaternion_turns_x_onto_the_direction(d) -> None:
    x, y, z, w = quaternion_x_to(np.array(d, dtype=float))
    v = np.array([x, y, z])
    e = np.array([1.0, 0.0, 0.0])
    rotated = e + 2 * w * np.cross(v, e) + 2 * np.cross(v, np.cross(v, e))
    assert np.allclose(rotated, np.array(d) / np.linalg.norm(d), atol=1e-9)
    assert np.isclose(x * x + y * y + z * z + w * w, 1.0)


def test_settings_from_environment(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("ANATOMAP_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("ANATOMAP_API_TOKENS", " a, b ,,")
    s = Settings()
    assert s.tokens == ("a", "b")
    assert s.database == tmp_path / "jobs.sqlite3" and s.scenario_store == tmp_path / "scenarios"


def test_concurrent_creates_respect_the_limit(tmp_path) -> None:
    from concurrent.futures import ThreadPoolExecutor

    store = JobStore(tmp_path / "jobs.sqlite3")

    def create(i: int) -> bool:
        try:
            store.create(store.new_id(), "sense", {"i": i}, max_queue=25)
        except QueueFull:
            return False
        return True

    with ThreadPoolExecutor(16) as pool:
        accepted = list(pool.map(create, range(60)))
    assert sum(accepted) == 25 == store.count("queued")


def test_recovery_removes_orphans_and_requeues(tmp_path) -> None:
    from anatomap.service.dispatcher import recover
    from anatomap.service.jobfiles import JobFiles

    settings = Settings(data_dir=tmp_path, max_attempts=2)
    settings.ensure_dirs()
    store = JobStore(settings.database)
    running, done = store.new_id(), store.new_id()
    for job_id in (running, done):
        store.create(job_id, "sense", {}, max_queue=10)
        JobFiles.of(settings.jobs_dir, job_id).dir.mkdir()
    store.claim_next()
    store.claim_next()
    store.finish(done, "succeeded")
    orphan = settings.jobs_dir / store.new_id()
    orphan.mkdir()
    (settings.uploads_dir / done).mkdir()  # upload of a finished job
    (settings.uploads_dir / "junk").mkdir()
    counts = recover(settings, store)
    assert counts["requeued"] == 1 and store.get(running).state == "queued"
    assert not orphan.exists() and not any(settings.uploads_dir.iterdir())
    assert (settings.jobs_dir / running).is_dir()


def test_manifest_cache_follows_the_file(tmp_path) -> None:
    import json
    import shutil

    from anatomap.planner.errors import ScenarioNotFound
    from anatomap.planner.storage import atomic_write_json
    from anatomap.service.jobs_service import manifest_of
    from anatomap.service.testing import seed_store

    (sid,) = seed_store(tmp_path)
    settings = Settings(data_dir=tmp_path)
    first = manifest_of(settings, sid)
    assert manifest_of(settings, sid) is first  # cached: one stat, no read
    path = settings.scenario_store / sid / "scenario.json"
    changed = {**json.loads(path.read_text()), "meta": {"note": "replaced"}}
    atomic_write_json(path, changed)  # a new file (inode), as the store writes one
    assert manifest_of(settings, sid)["meta"] == {"note": "replaced"}
    shutil.rmtree(settings.scenario_store / sid)
    with pytest.raises(ScenarioNotFound, match=sid):
        manifest_of(settings, sid)
