"""Service settings, read from the environment (prefix ``ANATOMAP_``) by the app factory.

Nothing here runs at import time: :func:`anatomap.service.app.create_app` builds a
:class:`Settings` (or takes one) and injects it into the routes as a dependency.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["Settings"]


class Settings(BaseSettings):
    """Everything the service is configured with.

    Paths left empty derive from ``data_dir``: the scenario store is
    ``<data_dir>/scenarios``, the job database ``<data_dir>/jobs.sqlite3`` and the
    per-job folders (event log, MCAP, result) ``<data_dir>/jobs/<id>/``.
    """

    model_config = SettingsConfigDict(env_prefix="ANATOMAP_", extra="forbid")

    data_dir: Path = Field(default=Path("anatomap-data"), description="Root of all service state.")
    store_dir: Path | None = Field(
        default=None, description="Scenario store (default data_dir/scenarios)."
    )
    db_path: Path | None = Field(
        default=None, description="SQLite job database (default data_dir/jobs.sqlite3)."
    )
    api_tokens: str = Field(
        default="", description="Comma-separated bearer tokens; empty disables authentication."
    )
    max_upload_bytes: int = Field(
        default=512 * 1024 * 1024,
        gt=0,
        description="Largest accepted upload (volume + segmentation).",
    )
    max_queue: int = Field(
        default=256, gt=0, description="Queued jobs beyond this are refused (429)."
    )
    workers: int = Field(default=2, gt=0, description="Worker processes of the local pool.")
    scheduler: str = Field(
        default="", description="Dask scheduler address; when set, jobs run on that cluster."
    )
    max_attempts: int = Field(
        default=2, gt=0, description="Runs of a job interrupted by a crash before it is failed."
    )
    max_iterations: int = Field(
        default=1000, gt=0, description="Cap on a job's stop.max_iterations."
    )
    max_hinges: int = Field(
        default=20000, gt=0, description="Cap on the hinge count of a job's map."
    )
    max_lattice_points: int = Field(
        default=300_000, gt=0, description="Cap on a job's query-lattice size."
    )
    max_sensing_pairs: float = Field(
        default=5e7, gt=0, description="Cap on a job's estimated vertex × cone-point pairs."
    )
    poll_interval_s: float = Field(
        default=0.1, gt=0, description="How often SSE and MCAP tails poll."
    )

    @property
    def scenario_store(self) -> Path:
        return self.store_dir or self.data_dir / "scenarios"

    @property
    def database(self) -> Path:
        return self.db_path or self.data_dir / "jobs.sqlite3"

    @property
    def jobs_dir(self) -> Path:
        return self.data_dir / "jobs"

    @property
    def uploads_dir(self) -> Path:
        return self.data_dir / "uploads"

    @property
    def tokens(self) -> tuple[str, ...]:
        return tuple(t.strip() for t in self.api_tokens.split(",") if t.strip())

    def ensure_dirs(self) -> None:
        for d in (self.data_dir, self.scenario_store, self.jobs_dir, self.uploads_dir):
            d.mkdir(parents=True, exist_ok=True)
        self.database.parent.mkdir(parents=True, exist_ok=True)
