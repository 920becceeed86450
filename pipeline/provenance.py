"""Provenance: file digests, header summaries and content-derived scenario ids."""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any

__all__ = ["PIPELINE_VERSION", "file_record", "scenario_id_for", "sha256_file"]

#: Bumped whenever the pipeline's output for the same inputs and parameters changes.
PIPELINE_VERSION = "1.0"


def sha256_file(path: str | os.PathLike[str], *, chunk_bytes: int = 8 << 20) -> str:
    """Hex sha256 of the file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk_bytes):
            h.update(block)
    return h.hexdigest()


def file_record(role: str, path: str | os.PathLike[str]) -> dict[str, Any]:
    """``{"role", "file", "bytes", "sha256"}`` for one input file."""
    p = Path(path)
    return {"role": role, "file": p.name, "bytes": p.stat().st_size, "sha256": sha256_file(p)}


def scenario_id_for(case_id: str, inputs: list[dict[str, Any]], params: dict[str, Any]) -> str:
    """``<case_id>-<8 hex>``: the case name and a digest of the inputs and parameters.

    Ingesting the same files with the same parameters gives the same id (so a second
    ingestion is a no-op); any change in either gives a new one.
    """
    payload = {
        "inputs": [r["sha256"] for r in inputs],
        "params": params,
        "pipeline_version": PIPELINE_VERSION,
    }
    digest = hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:8]
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", case_id).lstrip(".")[:110] or "case"
    return f"{safe}-{digest}"
