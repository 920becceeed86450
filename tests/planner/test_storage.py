"""anatomap.planner.storage: atomic, fsync'd writes."""

import json
import math
import os

import numpy as np
import pytest

from anatomap.planner import storage
from anatomap.planner.evaluation import write_json_atomic
from anatomap.planner.storage import (
    atomic_path,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    temp_sibling,
)


def _names(d):
    return sorted(p.name for p in d.iterdir())


def test_bytes_text_json_contents(tmp_path):
    atomic_write_bytes(tmp_path / "a.bin", b"\x00\x01binary")
    atomic_write_text(tmp_path / "b.md", "| a — b ± c |\n")
    doc = {"b": [1, 2.5, None], "a": "x"}
    atomic_write_json(tmp_path / "c.json", doc, indent=2, sort_keys=True)
    assert (tmp_path / "a.bin").read_bytes() == b"\x00\x01binary"
    assert (tmp_path / "b.md").read_bytes() == "| a — b ± c |\n".encode()
    assert (tmp_path / "c.json").read_text() == json.dumps(doc, indent=2, sort_keys=True)
    assert _names(tmp_path) == ["a.bin", "b.md", "c.json"]  # no temp files left


def test_overwrite_replaces_content(tmp_path):
    target = tmp_path / "x.txt"
    atomic_write_text(target, "old")
    atomic_write_text(target, "new")
    assert target.read_text() == "new"
    assert _names(tmp_path) == ["x.txt"]


def test_temp_sibling_is_hidden_unique_and_keeps_the_name(tmp_path):
    a, b = temp_sibling(tmp_path / "vol.nii.gz"), temp_sibling(tmp_path / "vol.nii.gz")
    assert a != b and a.parent == tmp_path
    assert a.name.startswith(storage.TEMP_PREFIX) and a.name.endswith("-vol.nii.gz")


def test_atomic_path_with_a_file_name_writer(tmp_path):
    target = tmp_path / "arrays.npz"
    with atomic_path(target) as tmp:
        assert tmp.parent == tmp_path and not tmp.exists()
        np.savez(tmp, x=np.arange(3))
    with np.load(target) as z:
        np.testing.assert_array_equal(z["x"], np.arange(3))
    assert _names(tmp_path) == ["arrays.npz"]


def test_failure_midway_keeps_old_file_and_leaves_no_temp(tmp_path):
    target = tmp_path / "result.json"
    atomic_write_json(target, {"v": 1})
    with pytest.raises(RuntimeError, match="disk full"), atomic_path(target) as tmp:
        with open(tmp, "wb") as f:
            f.write(b'{"v": 2, "trunc')
        raise RuntimeError("disk full")
    assert json.loads(target.read_text()) == {"v": 1}
    assert _names(tmp_path) == ["result.json"]


def test_unserialisable_json_keeps_old_file(tmp_path):
    target = tmp_path / "r.json"
    atomic_write_json(target, {"v": 1})
    with pytest.raises(TypeError):
        atomic_write_json(target, {"v": object()})
    with pytest.raises(ValueError):
        atomic_write_json(target, {"v": math.nan}, allow_nan=False)
    assert json.loads(target.read_text()) == {"v": 1}
    assert _names(tmp_path) == ["r.json"]


def test_writer_that_never_creates_the_file_raises(tmp_path):
    with pytest.raises(FileNotFoundError), atomic_path(tmp_path / "x"):
        pass
    assert _names(tmp_path) == []


def test_data_and_directory_are_fsynced(tmp_path, monkeypatch):
    synced = []
    real = os.fsync

    def spy(fd):
        synced.append(os.path.realpath(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(storage.os, "fsync", spy)
    atomic_write_text(tmp_path / "x.txt", "x")
    assert len(synced) == 2
    assert os.path.basename(synced[0]).startswith(storage.TEMP_PREFIX)  # the data, pre-rename
    assert synced[1] == os.path.realpath(tmp_path)  # then the directory


def test_write_json_atomic_keeps_nan_and_numpy(tmp_path):
    """evaluation.write_json_atomic writes NaN / Infinity tokens and plain numpy values."""
    doc = {"a": math.nan, "b": math.inf, "c": np.float32(0.5), "d": np.int64(3), "e": np.eye(2)}
    write_json_atomic(tmp_path / "results.json", doc)
    text = (tmp_path / "results.json").read_text()
    assert text == '{"a": NaN, "b": Infinity, "c": 0.5, "d": 3, "e": [[1.0, 0.0], [0.0, 1.0]]}'
    back = json.loads(text)
    assert math.isnan(back["a"]) and back["b"] == math.inf
    assert _names(tmp_path) == ["results.json"]


def test_service_and_batch_json_formats_are_unchanged(tmp_path):
    from anatomap.pipeline.batch import _write_json_atomic
    from anatomap.service.jobfiles import write_json_atomic as job_write

    doc = {"b": 1, "a": [1, 2], "p": tmp_path}
    job_write(tmp_path / "job.json", doc)
    assert (tmp_path / "job.json").read_text() == json.dumps(
        doc, separators=(",", ":"), default=str
    )
    _write_json_atomic(tmp_path / "sub" / "f.json", doc)  # creates the directory
    assert (tmp_path / "sub" / "f.json").read_text() == json.dumps(
        doc, indent=2, sort_keys=True, default=str
    )
