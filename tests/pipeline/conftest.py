"""Fixtures: small LiTS-format phantom pairs written with nibabel (real NIfTI files)."""

from __future__ import annotations

from pathlib import Path

import pytest

from anatomap.pipeline.phantoms import Phantom, write_pair
from anatomap.pipeline.testing import small_phantom


@pytest.fixture(scope="session")
def phantom() -> Phantom:
    return small_phantom()


@pytest.fixture(scope="session")
def pair_dir(tmp_path_factory: pytest.TempPathFactory, phantom: Phantom) -> Path:
    """A folder with ``volume-5.nii`` and ``segmentation-5.nii`` (do not modify)."""
    d = tmp_path_factory.mktemp("pair")
    write_pair(phantom, d / "volume-5.nii", d / "segmentation-5.nii")
    return d


@pytest.fixture(scope="session")
def ingested(tmp_path_factory: pytest.TempPathFactory, pair_dir: Path):
    """(IngestResult, Scenario) of the session phantom, ingested once."""
    from anatomap.pipeline.ingest import ingest_pair
    from anatomap.planner.scenario import load_scenario

    store = tmp_path_factory.mktemp("store")
    res = ingest_pair(pair_dir / "volume-5.nii", pair_dir / "segmentation-5.nii", store)
    return res, load_scenario(res.path)
