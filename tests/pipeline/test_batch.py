"""Batch ingestion: failure reports, resume after a kill, the Dask executor path."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from anatomap.pipeline.batch import REPORT_DIR, ingest_many
from anatomap.pipeline.discovery import discover
from anatomap.pipeline.phantoms import write_pair
from anatomap.pipeline.testing import small_phantom

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def lits_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three small LiTS pairs (LPS, RAS, RAI) and one corrupt pair (case 9)."""
    d = tmp_path_factory.mktemp("lits")
    for k, orientation in enumerate(("LPS", "RAS", "RAI")):
        write_pair(
            small_phantom(seed=20 + k, orientation=orientation, n_tumors=2),
            d / f"volume-{k}.nii",
            d / f"segmentation-{k}.nii",
        )
    (d / "volume-9.nii").write_bytes(b"garbage" * 100)
    (d / "segmentation-9.nii").write_bytes(b"garbage" * 100)
    return d


def test_failures_reported_batch_continues(lits_dir: Path, tmp_path: Path) -> None:
    store = tmp_path / "store"
    cases = discover([lits_dir])
    report = ingest_many(cases, store, workers=2, progress=False)
    assert [o.status for o in report.outcomes] == ["ingested"] * 3 + ["failed"]
    assert not report.ok
    bad = report.failed[0]
    assert bad.error_type == "InputError" and "volume-9.nii" in (bad.error or "")
    failure = json.loads((store / REPORT_DIR / "failures" / "lits-9.json").read_text())
    assert failure["case_id"] == "lits-9" and "not a readable NIfTI" in failure["error"]
    last = json.loads((store / REPORT_DIR / "last-report.json").read_text())
    assert (last["ingested"], last["failed"]) == (3, 1)
    assert "lits-9" in report.table() and "3 ingested, 0 skipped, 1 failed" in report.table()
    again = ingest_many(cases[:3], store, workers=1, progress=False)
    assert [o.status for o in again.outcomes] == ["skipped"] * 3 and again.ok


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "anatomap.cli.commands.ingest", *args]


def test_resume_after_kill(lits_dir: Path, tmp_path: Path) -> None:
    src = tmp_path / "in"
    src.mkdir()
    for k in range(2):
        for name in (f"volume-{k}.nii", f"segmentation-{k}.nii"):
            os.symlink(lits_dir / name, src / name)
    store = tmp_path / "store"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        _cli(str(src), "--store", str(store), "--workers", "1", "--no-progress"),
        cwd=ROOT,
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if list(store.glob("lits-*/scenario.json")):
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    done = {p.parent.name: p.stat().st_mtime_ns for p in store.glob("lits-*/scenario.json")}
    assert len(done) == 1, "killed after the first case and before the last"
    out = subprocess.run(
        _cli(str(src), "--store", str(store), "--workers", "1", "--no-progress", "--json"),
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    status = {c["scenario_id"]: c["status"] for c in report["cases"]}
    assert all(status[sid] == "skipped" for sid in done)
    assert sum(s == "ingested" for s in status.values()) == 1
    for p in store.glob("lits-*/scenario.json"):
        if p.parent.name in done:
            assert p.stat().st_mtime_ns == done[p.parent.name], "finished cases not redone"
    assert len(list(store.glob("lits-*/scenario.json"))) == 2


def test_stale_temp_folders_swept(tmp_path: Path) -> None:
    from anatomap.pipeline.batch import sweep_stale_temp

    old, fresh = tmp_path / ".tmp-lits-0-abc", tmp_path / ".tmp-lits-1-def"
    old.mkdir()
    fresh.mkdir()
    os.utime(old, (time.time() - 3600, time.time() - 3600))
    assert sweep_stale_temp(tmp_path) == [old.name]
    assert fresh.exists() and not old.exists()


def test_exit_status_nonzero_on_failure(lits_dir: Path, tmp_path: Path) -> None:
    from anatomap.cli.commands.ingest import main

    pair = f"{lits_dir / 'volume-9.nii'}:{lits_dir / 'segmentation-9.nii'}"
    assert main([pair, "--store", str(tmp_path / "s"), "--no-progress"]) == 1


def test_dask_local_cluster(lits_dir: Path, tmp_path: Path) -> None:
    """The ``--scheduler ADDR`` path: a real scheduler on loopback TCP, one worker."""
    from distributed import LocalCluster

    from anatomap.cli.commands.ingest import main

    src = tmp_path / "in"
    src.mkdir()
    for k in range(2):
        for name in (f"volume-{k}.nii", f"segmentation-{k}.nii"):
            os.symlink(lits_dir / name, src / name)
    store = tmp_path / "store"
    with LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=False,
        protocol="tcp://",
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        status = main([str(src), "--store", str(store), "--scheduler", address, "--no-progress"])
    assert status == 0
    report = json.loads((store / REPORT_DIR / "last-report.json").read_text())
    assert [c["status"] for c in report["cases"]] == ["ingested", "ingested"]
    assert len(list(store.glob("lits-*/scenario.json"))) == 2
