"""The job writer (anatomap.service.jobwriter): batches, the exact queue limit, nothing
half-written, recovery of a lost first event line; and kill -9 during a burst of
submissions against a real server."""

from __future__ import annotations

import asyncio
import os
import sqlite3
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import pytest

from anatomap.service.dispatcher import recover
from anatomap.service.eventlog import read_events
from anatomap.service.jobfiles import JobFiles
from anatomap.service.jobstore import BACKSTOP_PAGES, JobStore, QueueFull, WalCheckpointer
from anatomap.service.jobwriter import JobWriter, WriterStopped
from anatomap.service.settings import Settings
from anatomap.service.testing import TINY_CONFIG, Server, wait_state


def _writer(tmp_path: Path) -> tuple[JobWriter, JobStore, Path, list[int]]:
    store = JobStore(tmp_path / "jobs.sqlite3")
    jobs_dir = tmp_path / "jobs"
    wakes: list[int] = []
    return JobWriter(store, jobs_dir, lambda: wakes.append(1)), store, jobs_dir, wakes


def test_waiting_submissions_share_one_commit_and_the_limit_is_exact(tmp_path) -> None:
    writer, store, jobs_dir, wakes = _writer(tmp_path)
    ids = [store.new_id() for _ in range(12)]
    uploads = [tmp_path / "uploads" / i for i in ids]
    for u in uploads:
        u.mkdir(parents=True)
    # Handed over before the thread runs: one batch holds them all.
    futures = [
        writer.submit_nowait(i, "sense", {"n": k}, max_queue=8, cleanup=u)
        for k, (i, u) in enumerate(zip(ids, uploads, strict=True))
    ]
    writer.start()
    try:
        outcomes = [f.exception(timeout=30) or f.result() for f in futures]
    finally:
        writer.stop()
    accepted = [o for o in outcomes if not isinstance(o, BaseException)]
    refused = [o for o in outcomes if isinstance(o, BaseException)]
    assert len(accepted) == 8 and all(isinstance(r, QueueFull) for r in refused)
    assert "8 queued, limit 8" in str(refused[0])
    assert writer.batches == 1 and writer.batched_jobs == 8 and wakes == [1]
    assert store.count("queued") == 8
    # first come, first served; the returned job is the stored row
    assert [j.id for j in accepted] == ids[:8]
    for job in accepted:
        stored = store.get(job.id)
        assert stored == job
        files = JobFiles.of(jobs_dir, job.id)
        [(_, event)] = list(read_events(files.events))
        assert event["state"] == "queued" and event["kind"] == "sense"
        assert event["t"] == pytest.approx(job.created_at)
    # a refused job wrote nothing, and its upload is gone
    assert sorted(p.name for p in jobs_dir.iterdir()) == sorted(ids[:8])
    assert [u.exists() for u in uploads] == [True] * 8 + [False] * 4


def test_concurrent_submitters_never_exceed_the_limit(tmp_path) -> None:
    writer, store, jobs_dir, _ = _writer(tmp_path)
    writer.start()

    def submit(i: int) -> bool:
        try:
            writer.submit_nowait(store.new_id(), "sense", {"i": i}, max_queue=25).result(30)
        except QueueFull:
            return False
        return True

    try:
        with ThreadPoolExecutor(16) as pool:
            accepted = list(pool.map(submit, range(80)))
    finally:
        writer.stop()
    assert sum(accepted) == 25 == store.count("queued") == len(list(jobs_dir.iterdir()))
    assert writer.batches < 80  # submissions that waited shared a commit


def test_a_bad_submission_is_refused_alone_and_leaves_nothing(tmp_path) -> None:
    writer, store, jobs_dir, _ = _writer(tmp_path)
    good, bad = store.new_id(), store.new_id()
    f_bad = writer.submit_nowait(bad, "sense", {"x": object()}, max_queue=10)  # not JSON
    f_good = writer.submit_nowait(good, "sense", {"x": 1}, max_queue=10)
    writer.start()
    try:
        assert f_good.result(30).id == good
        assert isinstance(f_bad.exception(30), TypeError)
    finally:
        writer.stop()
    assert store.get(bad) is None and not (jobs_dir / bad).exists()
    assert store.get(good) is not None and (jobs_dir / good).is_dir()


def test_nothing_is_answered_before_the_commit(tmp_path) -> None:
    writer, store, _, wakes = _writer(tmp_path)
    ids = [store.new_id() for _ in range(3)]
    futures = [writer.submit_nowait(i, "sense", {}, max_queue=10) for i in ids]
    # Another connection holds the database's write lock for a moment.
    blocker = sqlite3.connect(store.path, timeout=1, isolation_level=None)
    blocker.execute("BEGIN IMMEDIATE")
    writer.start()
    try:
        time.sleep(0.3)
        assert not any(f.done() for f in futures)
        blocker.execute("ROLLBACK")
        assert [f.result(30).id for f in futures] == ids
    finally:
        writer.stop()
        blocker.close()
    assert wakes == [1] and store.count("queued") == 3


def test_commit_error_fails_the_whole_batch_with_nothing_left(tmp_path) -> None:
    writer, store, jobs_dir, wakes = _writer(tmp_path)
    ids = [store.new_id() for _ in range(3)]
    futures = [writer.submit_nowait(i, "sense", {}, max_queue=10) for i in ids]

    def failing_commit(**kw):  # type: ignore[no-untyped-def]
        from contextlib import contextmanager

        @contextmanager
        def cm():  # type: ignore[no-untyped-def]
            with original(**kw) as db:
                yield db
                raise sqlite3.OperationalError("disk I/O error")  # the commit failed

        return cm()

    original = store.write_transaction
    store.write_transaction = failing_commit  # type: ignore[method-assign]
    writer.start()
    try:
        errors = [f.exception(30) for f in futures]
    finally:
        writer.stop()
    assert all(isinstance(e, sqlite3.OperationalError) for e in errors)
    assert store.count("queued") == 0 and wakes == []
    assert not jobs_dir.exists() or not any(jobs_dir.iterdir())


def test_a_submission_cancelled_while_waiting_is_not_written(tmp_path) -> None:
    writer, store, jobs_dir, _ = _writer(tmp_path)
    upload = tmp_path / "upload"
    upload.mkdir()
    dropped, kept = store.new_id(), store.new_id()
    future = writer.submit_nowait(dropped, "sense", {}, max_queue=10, cleanup=upload)
    assert future.cancel()  # the request went away before the batch started
    done = writer.submit_nowait(kept, "sense", {}, max_queue=10)
    writer.start()
    try:
        assert done.result(30).id == kept
    finally:
        writer.stop()
    assert store.get(dropped) is None and not (jobs_dir / dropped).exists()
    assert not upload.exists()


def test_stop_finishes_what_was_handed_over_then_refuses(tmp_path) -> None:
    writer, store, _, _ = _writer(tmp_path)
    writer.start()
    futures = [writer.submit_nowait(store.new_id(), "sense", {}, max_queue=50) for _ in range(5)]
    writer.stop()
    assert all(f.done() and f.exception() is None for f in futures)
    with pytest.raises(WriterStopped, match="shutting down"):
        writer.submit_nowait(store.new_id(), "sense", {}, max_queue=50)
    assert isinstance(WriterStopped("x"), QueueFull)  # a 429: retry later


def test_async_submit_from_the_event_loop(tmp_path) -> None:
    writer, store, _, _ = _writer(tmp_path)
    writer.start()

    async def main() -> list[str]:
        jobs = await asyncio.gather(
            *(writer.submit(store.new_id(), "sense", {"i": i}, max_queue=50) for i in range(20))
        )
        return [j.id for j in jobs]

    try:
        ids = asyncio.run(main())
    finally:
        writer.stop()
    assert len(set(ids)) == 20 and store.count("queued") == 20
    assert threading.active_count() >= 1


def test_recovery_rewrites_a_queued_jobs_lost_first_line(tmp_path) -> None:
    settings = Settings(data_dir=tmp_path)
    settings.ensure_dirs()
    store = JobStore(settings.database)
    writer = JobWriter(store, settings.jobs_dir, lambda: None)
    writer.start()
    try:
        lost_line, lost_dir, torn = (
            writer.submit_nowait(store.new_id(), "sense", {}, max_queue=9).result(30).id
            for _ in range(3)
        )
    finally:
        writer.stop()
    # what a power cut may leave of files that were written but not fsync'd
    JobFiles.of(settings.jobs_dir, lost_line).events.write_bytes(b"")
    import shutil

    shutil.rmtree(JobFiles.of(settings.jobs_dir, lost_dir).dir)
    JobFiles.of(settings.jobs_dir, torn).events.write_bytes(b'{"t":1,"type":"sta')
    recover(settings, store)
    for job_id in (lost_line, lost_dir, torn):
        [(_, event)] = list(read_events(JobFiles.of(settings.jobs_dir, job_id).events))
        assert event["state"] == "queued" and event["kind"] == "sense"
        assert store.get(job_id).state == "queued"  # type: ignore[union-attr]


def test_kill9_during_a_burst_of_submissions_loses_no_accepted_job(make_server) -> None:
    """Every 202 survives a kill -9 that lands while submissions are being written; a
    submission that got no answer either exists whole or not at all (no orphan folder)."""
    server: Server = make_server("burst", ANATOMAP_WORKERS="1", ANATOMAP_MAX_QUEUE="1000")
    body = {"scenario_id": "tiny-0-0", "method": "ours", **TINY_CONFIG}
    body["stop"] = {"max_iterations": 2}
    accepted: list[str] = []
    stop = threading.Event()

    def client(k: int) -> None:
        with httpx.Client(base_url=server.url, timeout=10) as c:
            for i in range(1000):
                if stop.is_set():
                    return
                try:
                    r = c.post("/jobs", json={**body, "seed": k * 10_000 + i})
                except httpx.HTTPError:
                    return  # the server died under this request: no answer
                if r.status_code == 202:
                    accepted.append(r.json()["id"])

    threads = [threading.Thread(target=client, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 20
    while len(accepted) < 40 and time.monotonic() < deadline:
        time.sleep(0.01)
    server.kill9()  # submissions still in flight
    stop.set()
    for t in threads:
        t.join(15)
    assert len(accepted) >= 40
    server.start()
    with server.client() as c:
        jobs = {j["id"]: j for j in c.get("/jobs", params={"limit": 1000}).json()["jobs"]}
        assert set(accepted) <= set(jobs), "a job answered with 202 was lost"
        # every folder has its row and every queued row its first event line
        folders = {p.name for p in (server.data_dir / "jobs").iterdir()}
        assert folders == set(jobs)
        for job_id in list(jobs)[:5]:
            events = list(read_events(JobFiles.of(server.data_dir / "jobs", job_id).events))
            assert events and events[0][1]["state"] == "queued"
        last = accepted[-1]
        assert c.delete(f"/jobs/{last}").status_code in (200, 202, 409)
        assert wait_state(c, last, {"cancelled", "succeeded", "failed"}, timeout_s=60)


def test_no_answer_before_the_wal_fsync_that_holds_its_row(tmp_path) -> None:
    """The batch commits without an fsync of its own; its futures resolve (the 202) only
    after an fsync of the WAL file that began once the rows were committed."""
    writer, store, _, wakes = _writer(tmp_path)
    gate = threading.Event()
    committed_at_sync: list[set[str]] = []
    original = store.sync

    def gated_sync() -> None:
        committed_at_sync.append({j.id for j in store.list(state="queued")})
        assert gate.wait(30)
        original()

    store.sync = gated_sync  # type: ignore[method-assign]
    ids = [store.new_id() for _ in range(4)]
    futures = [writer.submit_nowait(i, "sense", {}, max_queue=10) for i in ids]
    writer.start()
    try:
        deadline = time.monotonic() + 30
        while not committed_at_sync and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        # committed (visible to any connection), but not answered and no worker woken
        assert store.count("queued") == 4
        assert not any(f.done() for f in futures) and wakes == []
        gate.set()
        assert [f.result(30).id for f in futures] == ids
    finally:
        gate.set()
        writer.stop()
    assert set(ids) <= set().union(*committed_at_sync) and wakes == [1]


def test_store_sync_fdatasyncs_the_wal_and_its_folder_once(tmp_path, monkeypatch) -> None:
    store = JobStore(tmp_path / "jobs.sqlite3")
    with store.write_transaction(synced=False) as db:
        db.execute(
            "INSERT INTO jobs (id, kind, state, params, created_at) "
            "VALUES ('a', 's', 'queued', '{}', 0)"
        )
    calls: list[tuple[str, str]] = []
    real_fsync, real_fdatasync = os.fsync, os.fdatasync

    def record(name: str, real: Any) -> Any:
        def call(fd: int) -> None:
            calls.append((name, os.readlink(f"/proc/self/fd/{fd}")))
            real(fd)

        return call

    monkeypatch.setattr(os, "fsync", record("fsync", real_fsync))
    monkeypatch.setattr(os, "fdatasync", record("fdatasync", real_fdatasync))
    store.sync()
    store.sync()
    wal = str(store.path) + "-wal"
    assert calls == [("fsync", str(tmp_path)), ("fdatasync", wal), ("fdatasync", wal)]
    # the connections: acceptances FULL, the relaxed one NORMAL, auto-checkpoint a backstop
    with store._connect() as full, store._connect(durable=False) as relaxed:
        assert full.execute("PRAGMA synchronous").fetchone()[0] == 2
        assert relaxed.execute("PRAGMA synchronous").fetchone()[0] == 1
        assert full.execute("PRAGMA wal_autocheckpoint").fetchone()[0] == BACKSTOP_PAGES


def test_store_sync_syncs_the_wal_it_opened_even_if_replaced_after_its_stat(
    tmp_path, monkeypatch
) -> None:
    """The race between sync's stat and its open: the stat saw another file (here: the
    inode of the database file), the open gets the real WAL; the WAL is still synced."""
    store = JobStore(tmp_path / "jobs.sqlite3")
    with store.write_transaction(synced=False) as db:
        db.execute(
            "INSERT INTO jobs (id, kind, state, params, created_at) "
            "VALUES ('a', 's', 'queued', '{}', 0)"
        )
    import anatomap.service.jobstore as jobstore_module

    stale = os.stat(store.path)  # what the stat saw: a file the WAL then replaced
    real_stat = os.stat

    def stat(path: Any, *args: Any, **kwargs: Any) -> Any:
        return stale if str(path).endswith("-wal") else real_stat(path, *args, **kwargs)

    monkeypatch.setattr(jobstore_module.os, "stat", stat)
    synced: list[str] = []
    real_fdatasync = os.fdatasync

    def fdatasync(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real_fdatasync(fd)

    monkeypatch.setattr(os, "fdatasync", fdatasync)
    store.sync()
    wal = str(store.path) + "-wal"
    assert synced == [wal]
    monkeypatch.undo()
    assert set(store._wal_fds) == {os.stat(wal).st_ino}  # keyed by the file it opened


def test_store_close_releases_the_wal_descriptors(tmp_path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite3")
    with store.write_transaction(synced=False) as db:
        db.execute(
            "INSERT INTO jobs (id, kind, state, params, created_at) "
            "VALUES ('a', 's', 'queued', '{}', 0)"
        )
    store.sync()
    (fd,) = store._wal_fds.values()
    assert os.readlink(f"/proc/self/fd/{fd}") == str(store.path) + "-wal"
    store.close()
    assert store._wal_fds == {}
    assert not os.path.exists(f"/proc/self/fd/{fd}") or (
        os.readlink(f"/proc/self/fd/{fd}") != str(store.path) + "-wal"
    )
    store.close()  # idempotent
    store.sync()  # and the store still works: the next sync opens the WAL again
    assert len(store._wal_fds) == 1
    store.close()


def test_outcomes_are_committed_in_the_writers_batches(tmp_path) -> None:
    writer, store, _, _ = _writer(tmp_path)
    writer.start()
    try:
        job = writer.submit_nowait(store.new_id(), "sense", {}, max_queue=1).result(30)
        claimed = store.claim_next()
        assert claimed is not None and claimed.id == job.id and claimed.attempts == 1
        done = writer.finish_nowait(job.id, "succeeded", summary={"n": 1}).result(30)
        assert done is True
        assert writer.finish_nowait(job.id, "failed", error="late").result(30) is False
        # the finished job frees its place in the queue within the same kind of batch
        writer.submit_nowait(store.new_id(), "sense", {}, max_queue=1).result(30)
    finally:
        writer.stop()
    final = store.get(job.id)
    assert final is not None and final.state == "succeeded" and final.summary == {"n": 1}
    with pytest.raises(WriterStopped):
        writer.finish_nowait(job.id, "failed")


def _bursts(store: JobStore, after_burst: Any) -> None:
    params = {"config": "x" * 2000}
    for _burst in range(15):
        for _ in range(20):
            job_id = store.new_id()
            store.create(job_id, "sense", params, max_queue=10**6)
            store.claim_next()
            store.finish(job_id, "succeeded")
        after_burst()


def test_checkpointer_keeps_the_wal_short(tmp_path) -> None:
    """Checkpoints run off the commits (PASSIVE, own connection), and once one has copied
    everything the WAL starts over: its file stays at the size of a burst or two, where
    SQLite's own threshold (BACKSTOP_PAGES) alone lets it grow with every commit."""
    alone = JobStore(tmp_path / "alone" / "jobs.sqlite3")
    _bursts(alone, lambda: None)
    grown = (tmp_path / "alone" / "jobs.sqlite3-wal").stat().st_size

    store = JobStore(tmp_path / "jobs.sqlite3")
    checkpointer = WalCheckpointer(store, delay_s=0.01)
    checkpointer.start()

    def wait_for_checkpoint() -> None:
        before = checkpointer.checkpoints
        deadline = time.monotonic() + 10
        while checkpointer.checkpoints < before + 1 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert checkpointer.checkpoints > before
        time.sleep(0.05)  # a checkpoint the last commits woke

    try:
        _bursts(store, wait_for_checkpoint)
    finally:
        checkpointer.stop()
    assert store.committed is None  # stopped: commits no longer wake it
    short = (tmp_path / "jobs.sqlite3-wal").stat().st_size
    assert short < grown / 4, (short, grown)
    assert store.count("succeeded") == alone.count("succeeded") == 300
