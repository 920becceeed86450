"""The ``phantoms``, ``scenarios`` and ``ingest`` commands, run in-process."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from anatomap.cli.commands import ingest as ingest_cmd
from anatomap.cli.commands import phantoms, scenarios


def test_phantoms_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        phantoms.main(
            ["--out", str(tmp_path), "--count", "2", "--seed", "3", "--shape", "64,64,24"]
        )
        == 0
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "segmentation-0.nii",
        "segmentation-1.nii",
        "volume-0.nii",
        "volume-1.nii",
    ]
    assert "volume-1.nii" in capsys.readouterr().out


def test_scenarios_list_and_show(
    ingested: tuple,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    res, _ = ingested
    store = tmp_path / "store"
    shutil.copytree(res.path, store / res.scenario_id)
    monkeypatch.setenv("ANATOMAP_STORE", str(store))
    assert scenarios.main(["list"]) == 0
    out = capsys.readouterr().out
    assert res.scenario_id in out and "vertices" in out
    assert scenarios.main(["show", res.scenario_id]) == 0
    manifest = json.loads(capsys.readouterr().out)
    assert manifest["id"] == res.scenario_id
    assert manifest["meta"]["inputs"][0]["file"] == "volume-5.nii"
    assert scenarios.main(["show", "no-such-id", "--store", str(store)]) == 2
    assert "no scenario" in capsys.readouterr().err
    import trimesh

    for ext in ("stl", "obj"):
        out = tmp_path / f"liver.{ext}"
        assert scenarios.main(["export", res.scenario_id, str(out)]) == 0
        mesh = trimesh.load(out, force="mesh")
        assert mesh.is_watertight and mesh.volume > 0


def test_ingest_command_spacing_option(
    phantom, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import nibabel as nib
    import numpy as np

    d = tmp_path / "in"
    d.mkdir()
    for data, name in ((phantom.hu, "volume-28.nii"), (phantom.labels, "segmentation-28.nii")):
        img = nib.Nifti1Image(data, np.eye(4))
        img.set_qform(np.eye(4), code=1)
        img.set_sform(np.eye(4), code=1)
        nib.save(img, d / name)
    store = tmp_path / "store"
    assert ingest_cmd.main([str(d), "--store", str(store), "--no-progress"]) == 1
    assert "identity affine" in capsys.readouterr().out
    assert (
        ingest_cmd.main([str(d), "--store", str(store), "--no-progress", "--spacing", "1.3,1.3,3"])
        == 0
    )
    (sid,) = [p.name for p in store.glob("lits-28-*")]
    manifest = json.loads((store / sid / "scenario.json").read_text())
    assert manifest["meta"]["header"]["volume"]["spacing_mm"] == [1.3, 1.3, 3.0]
    assert manifest["meta"]["warnings"]
    assert not (store / "_ingest" / "failures" / "lits-28.json").exists()
