"""Service settings, read from the environment (prefix ``ANATOMAP_``) by the app factory.

Nothing here runs at import time: :func:`anatomap.service.app.create_app` builds a
:class:`Settings` (or takes one) and injects it into the routes as a dependency.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from anatomap.pipeline.validation import Plausibility
from anatomap.planner.budget import WorkLimits

__all__ = ["LIMIT_ENV", "Settings"]

#: How each work limit is configured (named in 422 messages).
LIMIT_ENV = {
    "max_lattice_points": "ANATOMAP_MAX_LATTICE_POINTS",
    "max_sensing_pairs": "ANATOMAP_MAX_SENSING_PAIRS",
    "max_kernel_offsets": "ANATOMAP_MAX_KERNEL_OFFSETS",
    "max_steps_per_iteration": "ANATOMAP_MAX_STEPS_PER_ITERATION",
    "max_bytes": "ANATOMAP_MAX_JOB_BYTES",
    "max_ops": "ANATOMAP_MAX_JOB_OPS",
}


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
    max_kernel_offsets: float = Field(
        default=20_000,
        gt=0,
        description="Cap on the hinge offsets a job's map features try per lattice point "
        "(map.length_scale_factor × map.truncate in hinge spacings, cubed).",
    )
    max_steps_per_iteration: float = Field(
        default=20_000,
        gt=0,
        description="Cap on a job's sensing steps between map updates (replan_mm / step_mm).",
    )
    max_job_bytes: float = Field(
        default=3e9,
        gt=0,
        description="Cap on a job's estimated peak memory (bytes; anatomap.planner.budget).",
    )
    max_job_ops: float = Field(
        default=1e12,
        gt=0,
        description="Cap on a job's estimated operations over the whole episode.",
    )
    worker_memory_mb: int = Field(
        default=6144,
        ge=0,
        description="Address-space limit of each local worker (RLIMIT_AS, MB); a job that "
        "needs more fails with the reason. 0: no limit.",
    )
    worker_nice: int = Field(
        default=10,
        ge=0,
        le=19,
        description="CPU priority increment (nice) of each local worker: episodes are batch "
        "work and yield the CPU to the API's answers. 0: same priority as the server.",
    )
    job_timeout_s: float = Field(
        default=3600.0,
        gt=0,
        description="Wall-clock limit of one job run; past it the worker is stopped and the "
        "job failed with the reason.",
    )
    cancel_grace_s: float = Field(
        default=2.0,
        ge=0,
        description="After DELETE, how long a running job may take to stop at its next "
        "iteration before its worker is stopped (and replaced).",
    )
    max_body_bytes: int = Field(
        default=1024 * 1024,
        gt=0,
        description="Largest JSON request body (413 beyond); uploads have max_upload_bytes.",
    )
    ingest_min_slices: int = Field(
        default=8, gt=0, description="Fewest image slices along any axis an upload may have."
    )
    ingest_min_organ_cm3: float = Field(
        default=2.0, gt=0, description="Smallest liver (labels 1 + 2) an upload may hold (cm³)."
    )
    ingest_min_organ_extent_mm: float = Field(
        default=10.0,
        gt=0,
        description="Smallest liver extent along every axis of an upload (mm).",
    )
    ingest_min_eval_points: int = Field(
        default=200, gt=0, description="Fewest evaluation points an ingested scenario may have."
    )
    poll_interval_s: float = Field(
        default=0.1, gt=0, description="How often SSE and MCAP tails poll."
    )
    # Planning sessions (/sessions; see anatomap.service.sessions_host).
    session_processes: int = Field(
        default=1,
        gt=0,
        le=64,
        description="Session processes; sessions are sharded over them by id and each "
        "answers one step at a time (off the event loop).",
    )
    session_max_live: int = Field(
        default=8,
        gt=0,
        description="Sessions each session process keeps in memory (least recently used "
        "evicted first; an evicted session is rebuilt by replaying its log).",
    )
    session_max_count: int = Field(
        default=1000, gt=0, description="Sessions kept on disk; creating more is refused (429)."
    )
    session_max_points: int = Field(
        default=200_000, gt=0, description="Sensed points in one observation (422 beyond)."
    )
    session_max_poses: int = Field(
        default=2000, gt=0, description="Visited poses in one observation (422 beyond)."
    )
    session_snap_tolerance_mm: float = Field(
        default=0.5,
        gt=0,
        description="How far a reported point may lie from its query-lattice point (mm).",
    )
    session_deviation_tolerance_mm: float = Field(
        default=10.0,
        gt=0,
        description="How far a reported probe position may lie from the nearest workspace "
        "vertex (mm).",
    )
    session_timeout_s: float = Field(
        default=300.0,
        gt=0,
        description="Longest one session request may take (a rebuild by replay included); "
        "past it the session process is restarted and the request answered 503.",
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
    def sessions_dir(self) -> Path:
        return self.data_dir / "sessions"

    @property
    def uploads_dir(self) -> Path:
        return self.data_dir / "uploads"

    @property
    def errors_log(self) -> Path:
        return self.data_dir / "errors.log"

    @property
    def worker_pidfile(self) -> Path:
        return self.data_dir / "workers.json"

    def work_limits(self) -> WorkLimits:
        return WorkLimits(
            max_lattice_points=self.max_lattice_points,
            max_sensing_pairs=self.max_sensing_pairs,
            max_kernel_offsets=self.max_kernel_offsets,
            max_steps_per_iteration=self.max_steps_per_iteration,
            max_bytes=self.max_job_bytes,
            max_ops=self.max_job_ops,
        )

    def plausibility(self) -> Plausibility:
        return Plausibility(
            min_slices=self.ingest_min_slices,
            min_organ_cm3=self.ingest_min_organ_cm3,
            min_organ_extent_mm=self.ingest_min_organ_extent_mm,
            min_eval_points=self.ingest_min_eval_points,
        )

    @property
    def tokens(self) -> tuple[str, ...]:
        return tuple(t.strip() for t in self.api_tokens.split(",") if t.strip())

    def ensure_dirs(self) -> None:
        for d in (
            self.data_dir,
            self.scenario_store,
            self.jobs_dir,
            self.uploads_dir,
            self.sessions_dir,
        ):
            d.mkdir(parents=True, exist_ok=True)
        self.database.parent.mkdir(parents=True, exist_ok=True)
