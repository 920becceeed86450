"""Request and response models of the REST API (pydantic, ``extra="forbid"``)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from planner.config import METHODS

__all__ = [
    "SCENARIO_ID_PATTERN",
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
Section = dict[str, Any]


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

    The four sections take the fields of the planner's ``EpisodeConfig`` (sensor:
    ``depth_mm``, ``half_angle_deg``; map: ``hinges``, ``length_scale_factor``, ...;
    planner: ``lam``, ``xi``, ``replan_mm``, ``step_mm``, ``ei_floor``; stop: ``rule``,
    ``detection_target``, ``max_length_mm``, ``max_iterations``); unknown keys are 422.
    Without ``start_vertex`` the start is drawn from ``seed``.
    """

    scenario_id: str = Field(pattern=SCENARIO_ID_PATTERN, examples=["synthetic-0"])
    method: str = Field("ours", json_schema_extra={"enum": list(METHODS)})
    start_vertex: int | None = Field(None, ge=0, le=10_000_000)
    seed: int = Field(0, ge=0, le=2**32 - 1)
    sensor: Section = Field(default_factory=dict)
    map: Section = Field(default_factory=dict)
    planner: Section = Field(default_factory=dict)
    stop: Section = Field(default_factory=dict)

    def config(self) -> dict[str, Any]:
        return {"sensor": self.sensor, "map": self.map, "planner": self.planner, "stop": self.stop}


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
