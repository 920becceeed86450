"""Where a job keeps its files: ``<jobs_dir>/<job id>/``.

================  ============================================================
``events.jsonl``  the durable event log (:mod:`anatomap.service.eventlog`)
``attempt``       the attempt number the server last dispatched; a worker whose
                  attempt is no longer current abandons the run
``cancel``        cancellation flag, polled by the worker between iterations
``log-<n>.mcap``  the MCAP log attempt ``n`` is writing (+ ``.size`` sidecar)
``log.mcap``      the finished MCAP log (renamed into place when the run ends)
``result.json``   the full result, written atomically on success
================  ============================================================
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from anatomap.planner.storage import atomic_write_json
from anatomap.service.eventlog import EVENTS

__all__ = ["JOB_ID_PATTERN", "JobFiles", "write_json_atomic"]

JOB_ID_PATTERN = r"^[0-9a-f]{32}$"
_JOB_ID = re.compile(JOB_ID_PATTERN)


@dataclass(frozen=True)
class JobFiles:
    dir: Path

    @classmethod
    def of(cls, jobs_dir: Path, job_id: str) -> JobFiles:
        if not _JOB_ID.match(job_id):
            raise ValueError(f"invalid job id {job_id!r}")
        return cls(jobs_dir / job_id)

    @property
    def events(self) -> Path:
        return self.dir / EVENTS

    @property
    def attempt_file(self) -> Path:
        return self.dir / "attempt"

    @property
    def cancel_flag(self) -> Path:
        return self.dir / "cancel"

    @property
    def result(self) -> Path:
        return self.dir / "result.json"

    @property
    def mcap(self) -> Path:
        return self.dir / "log.mcap"

    def mcap_attempt(self, attempt: int) -> Path:
        return self.dir / f"log-{attempt}.mcap"

    def current_attempt(self) -> int:
        try:
            return int(self.attempt_file.read_text().strip() or 0)
        except (OSError, ValueError):
            return 0


def write_json_atomic(path: Path, data: Any) -> None:
    """Write compact JSON to ``path`` atomically and durably
    (:func:`anatomap.planner.storage.atomic_write_json`); unknown types become ``str``."""
    atomic_write_json(path, data, separators=(",", ":"), default=str)
