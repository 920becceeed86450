"""Request and response models of the planning-session API (``/sessions``).

Strict pydantic, unknown keys refused, NaN/±Infinity refused in every coordinate: a
malformed request is a 422 naming the field (``poses.0.points_mm.17.2``). The observation
body is validated inside the session process (:mod:`anatomap.service.sessionproc`), not
on the server's event loop: a paper-scale observation carries tens of thousands of points.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.planning.registry import available_methods
from anatomap.service.models import SCENARIO_ID_PATTERN

__all__ = [
    "DeviationIn",
    "InlineWorkspace",
    "MapSummary",
    "ObservationIn",
    "PoseReading",
    "Reading",
    "SegmentOut",
    "SessionCreate",
    "SessionPublic",
    "SessionStep",
]

Finite = Annotated[float, Field(allow_inf_nan=False)]
#: A 3-vector (a JSON list of 3 finite numbers; a list, so strict mode accepts JSON input
#: in both of pydantic's modes).
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Pair = Annotated[list[int], Field(min_length=2, max_length=2)]
Probability = Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class Reading(_Strict):
    """What one pose sensed: world points (RAS+ mm) on the session's query lattice
    (``GET /sessions/{id}/map`` lists it), each with a label (True: tumor) or a tumor
    probability (a label at ≥ 0.5 until the noisy observation model lands). A point
    farther than ``ANATOMAP_SESSION_SNAP_TOLERANCE_MM`` from every lattice point is
    refused; a lattice point outside the mapped tissue is counted and ignored."""

    points_mm: list[Vec3] = Field(default_factory=list)
    lattice_ids: list[Annotated[int, Field(ge=0, le=100_000_000)]] | None = Field(
        None,
        description="Instead of points_mm: the query-lattice ids of the points sensed "
        "(the order of GET /sessions/{id}/map's query_points_mm); a compact report.",
    )
    labels: list[bool] | None = None
    probabilities: list[Probability] | None = None

    @model_validator(mode="after")
    def _one_per_point(self) -> Reading:
        if self.labels is not None and self.probabilities is not None:
            raise ValueError("give labels or probabilities, not both")
        if self.lattice_ids is not None and self.points_mm:
            raise ValueError("give points_mm or lattice_ids, not both")
        where = "points_mm" if self.lattice_ids is None else "lattice_ids"
        n = len(self.points_mm) if self.lattice_ids is None else len(self.lattice_ids)
        values = self.labels if self.labels is not None else self.probabilities
        if values is None:
            if n:
                raise ValueError(f"{where} needs labels or probabilities (one per point)")
        elif len(values) != n:
            which = "labels" if self.labels is not None else "probabilities"
            raise ValueError(f"{which} has {len(values)} entries for {n} {where}")
        return self


class PoseReading(Reading):
    """A planned sensing pose the probe visited (``index`` into the segment's poses)."""

    index: int = Field(ge=0, le=1_000_000)


class DeviationIn(Reading):
    """The probe left the plan: it is now at ``position_mm`` (snapped to the nearest
    workspace vertex within ``ANATOMAP_SESSION_DEVIATION_TOLERANCE_MM``), where it
    sensed ``points_mm`` (optional)."""

    position_mm: Vec3


class ObservationIn(_Strict):
    """``POST /sessions/{id}/observations``.

    ``seq``: the client's sequence number, strictly increasing; a retry with an applied
    ``seq`` (same body) gets the same answer and is not applied twice. ``segment``: the
    iteration of the segment reported on (checked when given). Then either
    ``simulate: true`` (a scenario session senses the whole segment against its truth),
    or the planned ``poses`` the probe visited, in order from the first, each with what
    it sensed, and/or a ``deviation``. A report that stops inside an edge without a
    deviation leaves the probe at its last pose (snapped to the nearest vertex).
    """

    seq: int = Field(ge=0, le=2**53)
    segment: int | None = Field(None, ge=0, le=10_000_000)
    simulate: bool = False
    poses: list[PoseReading] = Field(default_factory=list)
    deviation: DeviationIn | None = None


class InlineWorkspace(_Strict):
    """A sensor workspace given inline: poses on the surface (RAS+ mm), their inward unit
    normals, and undirected edges between pose indices (lengths are computed)."""

    positions_mm: list[Vec3] = Field(min_length=2, max_length=20_000)
    normals: list[Vec3] = Field(min_length=2, max_length=20_000)
    edges: list[Pair] = Field(min_length=1, max_length=200_000)
    grid_ij: list[Pair] | None = Field(
        None, description="Grid row/column per pose (for coverage planners); optional."
    )


class SessionCreate(_Strict):
    """``POST /sessions``: a stored scenario (``scenario_id``: its workspace, anatomy and,
    for simulation and detection, its truth), or an inline ``workspace`` plus
    ``anatomy_box_mm`` (no truth: the map stop rule is required). ``config`` is the one
    :class:`~anatomap.planner.config.EpisodeConfig` (a prior, where the config has one,
    is its section). The probe starts at ``start_vertex``, or at the workspace vertex
    nearest ``start_position_mm``, or (neither) at the vertex drawn from ``seed`` as in
    batch evaluation. ``start_reading``: what the probe sensed there; without it a
    scenario session senses the start pose against its truth."""

    scenario_id: str | None = Field(None, pattern=SCENARIO_ID_PATTERN)
    workspace: InlineWorkspace | None = None
    anatomy_box_mm: Annotated[list[Vec3], Field(min_length=2, max_length=2)] | None = None
    method: str = Field(
        "ours",
        description="A built-in method or an installed plugin.",
        json_schema_extra={"enum": list(available_methods())},
    )
    seed: int = Field(0, ge=0, le=2**32 - 1)
    start_vertex: int | None = Field(None, ge=0, le=10_000_000)
    start_position_mm: Vec3 | None = None
    start_reading: Reading | None = None
    config: EpisodeConfig = Field(default_factory=EpisodeConfig)

    @model_validator(mode="after")
    def _one_source(self) -> SessionCreate:
        if (self.scenario_id is None) == (self.workspace is None):
            raise ValueError("give scenario_id or workspace (with anatomy_box_mm), not both")
        if self.workspace is not None and self.anatomy_box_mm is None:
            raise ValueError("an inline workspace needs anatomy_box_mm")
        if self.start_vertex is not None and self.start_position_mm is not None:
            raise ValueError("give start_vertex or start_position_mm, not both")
        return self


class SegmentOut(_Strict):
    """The next path: ``vertices`` (the probe's vertex first) and the sensing poses along
    it (every ``planner.step_mm``), positions in mm and in metres, unit sensor axes."""

    iteration: int
    goal: int
    vertices: list[int]
    steps: list[int]
    positions_mm: list[list[float]]
    positions_m: list[list[float]]
    axes: list[list[float]]
    vertex_positions_mm: list[list[float]]
    vertex_positions_m: list[list[float]]


class MapSummary(_Strict):
    iteration: int
    max_ei: float
    residual_fraction: float
    arc_length_mm: float
    observed_points: int
    detection_fraction: float | None = None


class SessionStep(_Strict):
    """The answer to a create or an observation."""

    id: str
    seq: int | None
    segment: SegmentOut | None
    summary: MapSummary
    done: bool
    stop_reason: str
    ignored_points: int = 0


class SessionPublic(_Strict):
    id: str
    state: Literal["active", "done"]
    scenario_id: str | None
    method: str
    seed: int
    start_vertex: int
    created_at: float
    last_seq: int | None
    segment: SegmentOut | None
    summary: MapSummary
    done: bool
    stop_reason: str
    path: list[int]
    config: dict[str, Any]
    links: dict[str, str]
    ignored_points: int = 0
