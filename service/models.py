"""Request and response models of the REST API (pydantic, ``extra="forbid"``)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from anatomap.planner.config import (
    EpisodeConfig,
    MapConfig,
    MethodsConfig,
    PlannerConfig,
    PriorConfig,
    SensorConfig,
    StopConfig,
)
from anatomap.planner.planning.registry import available_methods

__all__ = [
    "INVALID_INPUT",
    "SCENARIO_ID_PATTERN",
    "ErrorBody",
    "FieldError",
    "Health",
    "JobCreate",
    "JobList",
    "JobPublic",
    "Progress",
    "ScenarioList",
    "ScenarioPublic",
]

SCENARIO_ID_PATTERN = r"^[A-Za-z0-9_-][A-Za-z0-9._-]{0,127}$"
JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Health(_Model):
    status: Literal["ok"] = "ok"
    version: str
    queued: int
    running: int
    executor: str


class ScenarioPublic(_Model):
    """A stored scenario's manifest (no arrays)."""

    id: str
    counts: dict[str, int]
    tumors: list[dict[str, Any]]
    anatomy_box_mm: list[list[float]]
    has_surface: bool
    meta: dict[str, Any]


class ScenarioList(_Model):
    scenarios: list[ScenarioPublic]


class JobCreate(_Model):
    """A sensing job: one episode of ``method`` on a stored scenario.

    The sections ``sensor``, ``map``, ``planner``, ``stop``, ``methods`` and ``prior``
    (a pre-operative CT prior: ``{"prior": {"source": "ct"}}``) are the
    planner's :class:`~anatomap.planner.config.EpisodeConfig` sections themselves (same
    fields, defaults, bounds and strictness as ``--set`` and results.json): a string is
    not a bool, ``true`` is not a number, NaN/Infinity and unknown keys are refused (422
    naming the field, e.g. ``map.hinges.0``). Omitted fields take their defaults; the job
    stores the full validated config. Without ``start_vertex`` the start is drawn from
    ``seed``.
    """

    model_config = ConfigDict(extra="forbid", strict=True)

    scenario_id: str = Field(pattern=SCENARIO_ID_PATTERN, examples=["synthetic-0"])
    method: str = Field(
        "ours",
        description="A built-in method or an installed plugin (entry-point group "
        "anatomap.planners); the enum lists those found when the service started.",
        json_schema_extra={"enum": list(available_methods())},
    )
    start_vertex: int | None = Field(None, ge=0, le=10_000_000)
    seed: int = Field(0, ge=0, le=2**32 - 1)
    sensor: SensorConfig = Field(default_factory=SensorConfig)
    map: MapConfig = Field(default_factory=MapConfig)
    planner: PlannerConfig = Field(default_factory=PlannerConfig)
    stop: StopConfig = Field(default_factory=StopConfig)
    methods: MethodsConfig = Field(default_factory=MethodsConfig)
    prior: PriorConfig = Field(default_factory=PriorConfig)

    def config(self) -> EpisodeConfig:
        """The episode config these sections make (already validated)."""
        return EpisodeConfig(
            sensor=self.sensor,
            map=self.map,
            planner=self.planner,
            stop=self.stop,
            methods=self.methods,
            prior=self.prior,
        )


class FieldError(_Model):
    """One invalid input: where (``loc`` as FastAPI gives it, ``field`` dotted without
    the ``body``/``query``/``path`` prefix of the body), pydantic's error type and message."""

    loc: list[str | int]
    field: str
    type: str
    msg: str


class ErrorBody(_Model):
    """An error response: a one-line ``detail`` naming the field(s), the error class, and
    for request validation errors (422) one entry per invalid field. Input values are
    never echoed raw: ``detail`` shows short scalars escaped, and summarises the rest."""

    detail: str
    error: str
    errors: list[FieldError] | None = None


class Progress(_Model):
    iteration: int | None = None
    arc_length_mm: float | None = None
    detection_fraction: float | None = None
    max_ei: float | None = None


class JobPublic(_Model):
    id: str
    kind: Literal["sense", "ingest"]
    state: JobState
    params: dict[str, Any]
    created_at: float
    started_at: float | None
    finished_at: float | None
    attempts: int
    cancel_requested: bool
    error: str | None
    progress: Progress
    timings: dict[str, float | None]
    summary: dict[str, Any] | None
    links: dict[str, str]


class JobList(_Model):
    jobs: list[JobPublic]


#: The 422 of every route with parameters or a body (FastAPI's default documents its own
#: error list; the service answers with :class:`ErrorBody`, see ``service/errors.py``).
INVALID_INPUT: dict[int | str, dict[str, Any]] = {
    422: {"model": ErrorBody, "description": "invalid input; ``detail`` names the field(s)"}
}
