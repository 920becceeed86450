"""The work an episode will do, estimated before it runs (a pure function of the config).

:func:`estimate_work` turns an :class:`~anatomap.planner.config.EpisodeConfig` and the
sizes of a scenario (:class:`ScenarioSize`: workspace vertices, anatomy box, evaluation
points) into a :class:`WorkEstimate`: the sizes of the arrays an episode allocates and
the operations it performs, each as a named *term* with the config fields that drive it.
:func:`check_work` compares an estimate with :class:`WorkLimits` and raises
:class:`WorkLimitExceeded` (a :class:`~anatomap.planner.errors.ConfigError`) naming the
field behind the largest offending term. The service calls it before accepting a job.

What the terms model (Q query points, N workspace vertices, K lattice points per cone,
M hinges, k kernel features per point, S kernel offsets tried per point):

- ``lattice``: the query lattice over the anatomy box, ``Q = Π ⌈box/lattice_mm⌉``
  (an upper bound: only points inside the organ and in reach are kept);
- ``cone_ball``: the integer offsets of the cone's enclosing ball, tried for every pose
  in batches of 32 (``sensor.depth_mm``, ``sensor.half_angle_deg``, ``map.lattice_mm``);
- ``incidence``: the (N × Q) vertex-cone incidence, ``N · K`` entries, built once, kept
  in row and column form;
- ``features``: the map's sparse RBF features of the lattice and of the evaluation
  points, ``(Q + E) · k`` entries, computed by trying ``S`` hinge offsets per point
  (``map.length_scale_factor · map.truncate`` hinge spacings, ``map.hinges``);
- ``precision``: the map's sparse precision, ``M · k₂`` entries (hinges within twice
  the kernel cut), and the conjugate-gradient solves on it every update;
- ``sensing``: sensing steps per iteration, ``replan / planner.step_mm``, each a cone of
  K points queued for the next map update;
- ``hideable``: the per-iteration erosion of the lattice box by a ball of
  ``stop.min_tumor_radius_mm`` (``C · B`` cell operations, and scipy's ``B²`` offsets);
- ``search``: path searches per iteration (``methods.*.candidates``, ``first_k ·
  second_k``) over the workspace graph.

The estimate errs high (it counts box cells, not organ cells): a job it accepts fits; it
refuses only what is far beyond the paper's settings. All arithmetic is in floats that
saturate at ``inf`` (no overflow, whatever the inputs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from anatomap.planner.config import REPLAN_FIELDS, EpisodeConfig
from anatomap.planner.errors import ConfigError

__all__ = [
    "ScenarioSize",
    "Term",
    "WorkEstimate",
    "WorkLimitExceeded",
    "WorkLimits",
    "check_work",
    "estimate_work",
]

#: Bytes per sparse entry: float64 value + int32 index (scipy's CSR below 2³¹ entries).
_ENTRY = 12
#: Bytes per incidence pair while it is built (int64 pose + id, COO → CSR, sorted) and
#: kept (CSR + CSC, bool + int32).
_PAIR_BUILD = 32
#: Bytes per (pose, ball offset) in a batch of the cone test (int64 cells, masks, copies).
_BALL_ENTRY = 100
_BALL_BATCH = 32
#: Conjugate-gradient iterations assumed per map update (the solver stops at 500).
_CG_ITERS = 50
#: Bytes the interpreter, numpy/scipy and the scenario take before any of the above.
_BASE_BYTES = 400e6


#: The replanning distance each built-in method uses (config path → field name).
def _mul(*xs: float) -> float:
    """Product saturating at ``inf`` (never raises OverflowError)."""
    out = 1.0
    for x in xs:
        try:
            out *= float(x)
        except OverflowError:
            return math.inf
        if math.isinf(out) or math.isnan(out):
            return math.inf
    return out


def _ceil(x: float) -> float:
    return math.inf if not math.isfinite(x) else float(math.ceil(x))


@dataclass(frozen=True)
class ScenarioSize:
    """What the estimate needs of a scenario (all in its manifest).

    Attributes
    ----------
    n_vertices : int — workspace vertices (poses).
    box_mm : (3,) float — the anatomy box's edge lengths (mm).
    n_eval_points : int — evaluation lattice points.
    """

    n_vertices: int
    box_mm: tuple[float, float, float]
    n_eval_points: int = 0

    @classmethod
    def from_manifest(cls, manifest: dict[str, Any]) -> ScenarioSize:
        """From a stored scenario's manifest; raises ``ValueError`` when it lacks sizes."""
        counts = manifest.get("counts") or {}
        lo, hi = (list(map(float, corner)) for corner in manifest["anatomy_box_mm"])
        box = tuple(max(h - low, 0.0) for low, h in zip(lo, hi, strict=True))
        if len(box) != 3:
            raise ValueError("anatomy_box_mm must have three coordinates per corner")
        return cls(
            n_vertices=int(counts.get("vertices", 0)),
            box_mm=(box[0], box[1], box[2]),
            n_eval_points=int(counts.get("eval_points", 0)),
        )


@dataclass(frozen=True)
class Term:
    """One named part of the estimate: its size and the fields that set it."""

    name: str
    bytes: float
    ops: float
    fields: tuple[str, ...]
    detail: str


@dataclass(frozen=True)
class WorkEstimate:
    """The estimate: named terms, their total memory (bytes) and operations."""

    terms: tuple[Term, ...]
    lattice_points: float
    cone_points: float
    ball_cells: float
    features_per_point: float
    kernel_offsets: float
    steps_per_iteration: float
    iterations: int
    extra: dict[str, float] = field(default_factory=dict)

    @property
    def peak_bytes(self) -> float:
        return _BASE_BYTES + sum(t.bytes for t in self.terms)

    @property
    def total_ops(self) -> float:
        return sum(t.ops for t in self.terms)

    def largest(self, key: str) -> Term:
        return max(self.terms, key=lambda t: getattr(t, key))

    def to_dict(self) -> dict[str, Any]:
        return {
            "peak_bytes": self.peak_bytes,
            "total_ops": self.total_ops,
            "lattice_points": self.lattice_points,
            "cone_points": self.cone_points,
            "ball_cells": self.ball_cells,
            "features_per_point": self.features_per_point,
            "kernel_offsets": self.kernel_offsets,
            "steps_per_iteration": self.steps_per_iteration,
            "terms": {t.name: {"bytes": t.bytes, "ops": t.ops} for t in self.terms},
        }


def _ball_cells(r_cells: float) -> float:
    """Lattice cells a structuring ball of radius ``r_cells`` spans (its bounding
    estimate, saturating at ``inf``)."""
    return _mul(4.0 / 3.0 * math.pi, r_cells + 1.0, r_cells + 1.0, r_cells + 1.0)


def _replan(config: EpisodeConfig, method: str) -> tuple[float, str]:
    """The replanning distance ``method`` executes per iteration, and its field."""
    path = REPLAN_FIELDS.get(method, ("planner", "replan_mm"))  # a plugin: the shared one
    if path is None:  # never replans: the whole path, bounded by the length budget
        return float(config.stop.max_length_mm), "stop.max_length_mm"
    value: Any = config
    for part in path:
        value = getattr(value, part)
    if value is not None:
        return float(value), ".".join(path)
    return float(config.planner.replan_mm), "planner.replan_mm"


def estimate_work(config: EpisodeConfig, size: ScenarioSize, method: str = "ours") -> WorkEstimate:
    """The estimated memory and operations of one episode of ``method`` (see the module
    docstring for the terms); pure, and finite or ``inf`` for any input."""
    lat = config.map.lattice_mm
    box = size.box_mm
    n = float(max(size.n_vertices, 1))
    cells = [_ceil(d / lat) if d > 0 else 1.0 for d in box]
    q = _mul(*cells)
    box_mm3 = _mul(*box)
    cell_mm3 = lat**3

    # The cone and its enclosing ball, clipped by the box (a cone cannot see past it).
    depth = config.sensor.depth_mm
    radius = _mul(depth, config.sensor.tan_half_angle)
    cone_mm3 = _mul(math.pi / 3.0, radius, radius, depth)
    k_cone = min(q, _mul(min(cone_mm3, box_mm3), 1.0 / cell_mm3))
    c = min(depth, (depth * depth + min(radius, 1e150) ** 2) / (2 * depth))
    ball_r = max(c, math.hypot(depth - c, min(radius, 1e150)))
    ball_cells = _ball_cells(ball_r / lat)
    sensor_fields = ("sensor.half_angle_deg", "sensor.depth_mm", "map.lattice_mm")

    terms: list[Term] = []
    terms.append(
        Term(
            "cone_ball",
            _mul(_BALL_BATCH, ball_cells, _BALL_ENTRY),
            _mul(n, ball_cells),
            sensor_fields,
            f"the sensor cone's enclosing ball spans {ball_cells:.3g} lattice cells, tried "
            "for every pose",
        )
    )
    pairs = _mul(n, k_cone)
    terms.append(
        Term(
            "incidence",
            _mul(pairs, _PAIR_BUILD),
            pairs,
            sensor_fields,
            f"{n:.0f} vertex cones of about {k_cone:.3g} lattice points each "
            f"({pairs:.3g} pose-point pairs)",
        )
    )

    # Map features: hinges within truncate · ℓ of a point, found among S offsets.
    hinges = config.map.lattice_shape(box)
    m = float(math.prod(hinges))
    spacing = [d / (h - 1) if d > 0 else 1.0 for d, h in zip(box, hinges, strict=True)]
    ell = config.map.length_scale_factor * (sum(spacing) / 3.0)
    cut = config.map.truncate * ell
    half = [_ceil(cut / s) for s in spacing]
    offsets = _mul(*[2.0 * h + 1.0 for h in half])
    within = [min(float(hh), 2.0 * h + 1.0) for hh, h in zip(hinges, half, strict=True)]
    ball_frac = math.pi / 6.0  # a ball fills π/6 of its cube
    k_feat = max(1.0, min(m, _mul(*within, ball_frac)))
    pts = q + float(size.n_eval_points)
    map_fields = ("map.length_scale_factor", "map.truncate", "map.hinges")
    terms.append(
        Term(
            "features",
            _mul(pts, k_feat, _ENTRY, 2.0) + _mul(min(4e5, offsets), 3 * 8 * 4),
            _mul(pts, offsets),
            map_fields,
            f"{k_feat:.3g} kernel features per point over {pts:.3g} lattice and evaluation "
            f"points, each found among {offsets:.3g} hinge offsets",
        )
    )
    within2 = [min(float(hh), 4.0 * h + 1.0) for hh, h in zip(hinges, half, strict=True)]
    k2 = max(1.0, min(m, _mul(*within2, ball_frac)))
    prec_nnz = _mul(m, k2)
    iterations = int(config.stop.max_iterations)
    em = float(config.map.em_iterations)
    cg = _CG_ITERS if config.map.update == "coupled" else 1
    terms.append(
        Term(
            "precision",
            _mul(prec_nnz, _ENTRY, 4.0),
            _mul(iterations, em, cg, prec_nnz),
            ("map.hinges", "map.length_scale_factor", "map.truncate"),
            f"a {m:.0f}-hinge precision with {k2:.3g} entries per row, solved "
            f"{em:.0f} times per iteration",
        )
    )
    terms.append(
        Term(
            "prediction",
            _mul(q, 8.0, 12.0),
            _mul(iterations, q, k_feat, 4.0),
            ("stop.max_iterations", "map.lattice_mm"),
            f"EI over {q:.3g} lattice points every iteration",
        )
    )

    # Sensing: steps per iteration, each queueing a cone's points for the map update.
    replan, replan_field = _replan(config, method)
    replan = min(replan, config.stop.max_length_mm)
    steps = max(1.0, _ceil(replan / config.planner.step_mm))
    pending = _mul(steps, k_cone)
    terms.append(
        Term(
            "sensing",
            _mul(pending, 8.0, 3.0) + _mul(min(pending, q), k_feat, _ENTRY, 3.0),
            _mul(iterations, pending, 20.0),
            ("planner.step_mm", replan_field, "sensor.depth_mm"),
            f"{steps:.3g} sensing steps per iteration ({replan_field} / planner.step_mm) "
            f"of {k_cone:.3g} points each",
        )
    )

    # Hideable tissue: erosion and dilation of the lattice box by a ball, every iteration.
    ball = _ball_cells(config.stop.min_tumor_radius_mm / lat)
    # scipy's binary erosion keeps offsets per structure element and border case: about
    # 17 · B² bytes (measured: a 4169-cell ball 0.29 GB, a 14147-cell ball 3.2 GB).
    terms.append(
        Term(
            "hideable",
            _mul(q, 4.0) + _mul(17.0, ball, ball),
            _mul(iterations, 2.0, _mul(q, ball) + _mul(ball, ball)),
            ("stop.min_tumor_radius_mm", "map.lattice_mm", "stop.max_iterations"),
            f"erosion by a {ball:.3g}-cell ball over {q:.3g} lattice cells every iteration",
        )
    )

    # gain-lesion: the dilation of its tumor readings by the evidence ball, every iteration.
    if method == "gain-lesion":
        ev_ball = _ball_cells(config.methods.gain_lesion.evidence_radius_mm / lat)
        terms.append(
            Term(
                "evidence",
                _mul(q, 4.0) + _mul(17.0, ev_ball, ev_ball),
                _mul(iterations, _mul(q, ev_ball) + _mul(ev_ball, ev_ball)),
                ("methods.gain_lesion.evidence_radius_mm", "map.lattice_mm"),
                f"dilation by a {ev_ball:.3g}-cell ball over {q:.3g} lattice cells every iteration",
            )
        )

    # Path searches: Dijkstra/A* over the workspace graph (E ≈ 4N edges).
    searches = 2.0
    search_field = "stop.max_iterations"
    if method in ("gain-rate", "gain-hideable"):
        section = getattr(config.methods, method.replace("-", "_"))
        searches += float(section.candidates)
        search_field = f"methods.{method.replace('-', '_')}.candidates"
    elif method in ("gain-lookahead", "gain-lesion"):
        section = getattr(config.methods, method.replace("-", "_"))
        searches += float(section.candidates + section.first_k * section.second_k)
        search_field = f"methods.{method.replace('-', '_')}.second_k"
    graph = _mul(n, 5.0, math.log2(n + 2.0))
    terms.append(
        Term(
            "search",
            _mul(n, 64.0),
            _mul(iterations, searches, graph),
            (search_field, "stop.max_iterations"),
            f"{searches:.0f} path searches per iteration over {n:.0f} vertices",
        )
    )
    return WorkEstimate(
        terms=tuple(terms),
        lattice_points=q,
        cone_points=k_cone,
        ball_cells=ball_cells,
        features_per_point=k_feat,
        kernel_offsets=offsets,
        steps_per_iteration=steps,
        iterations=iterations,
        extra={"hinges": m, "precision_entries": prec_nnz},
    )


class WorkLimitExceeded(ConfigError):
    """A job's estimated work exceeds a limit; ``field`` names the config field (dotted)
    that drives the largest offending term."""

    def __init__(self, message: str, field: str) -> None:
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class WorkLimits:
    """Limits on one job (the service's defaults in parentheses; see its settings).

    Attributes
    ----------
    max_lattice_points : float — query lattice size (300 000).
    max_sensing_pairs : float — vertex × cone-point pairs of the incidence (5e7).
    max_kernel_offsets : float — hinge offsets tried per point by the features (20 000).
    max_steps_per_iteration : float — sensing steps between map updates (20 000).
    max_bytes : float — estimated peak memory (3 GB).
    max_ops : float — estimated operations over the whole episode (1e12).
    """

    max_lattice_points: float = 300_000
    max_sensing_pairs: float = 5e7
    max_kernel_offsets: float = 20_000
    max_steps_per_iteration: float = 20_000
    max_bytes: float = 3e9
    max_ops: float = 1e12


def _fmt(x: float) -> str:
    return "inf" if math.isinf(x) else f"{x:.3g}"


def check_work(
    config: EpisodeConfig,
    size: ScenarioSize,
    limits: WorkLimits,
    method: str = "ours",
    *,
    names: dict[str, str] | None = None,
) -> WorkEstimate:
    """The estimate, or :class:`WorkLimitExceeded` naming the field behind the first limit
    passed. ``names`` maps a limit's attribute to how the caller configures it (e.g. an
    environment variable), for the message."""
    est = estimate_work(config, size, method)
    names = names or {}

    def refuse(limit: str, what: str, term: Term | None, field: str) -> WorkLimitExceeded:
        where = f" ({names[limit]})" if limit in names else ""
        because = f": {term.detail}" if term is not None else ""
        return WorkLimitExceeded(
            f"{field}: {what}, more than this server allows{where}{because}; "
            "change that field (or the fields it multiplies with)",
            field,
        )

    by_name = {t.name: t for t in est.terms}
    if est.lattice_points > limits.max_lattice_points:
        raise refuse(
            "max_lattice_points",
            f"map.lattice_mm = {config.map.lattice_mm} gives {_fmt(est.lattice_points)} lattice "
            f"points over this scenario's anatomy box (limit {_fmt(limits.max_lattice_points)})",
            None,
            "map.lattice_mm",
        )
    if est.ball_cells > limits.max_lattice_points:
        raise refuse(
            "max_lattice_points",
            f"the sensor cone's enclosing ball spans {_fmt(est.ball_cells)} lattice cells "
            f"(limit {_fmt(limits.max_lattice_points)})",
            None,
            _sensor_field(config),
        )
    pairs = by_name["incidence"].ops
    if pairs > limits.max_sensing_pairs:
        raise refuse(
            "max_sensing_pairs",
            f"about {_fmt(pairs)} pose-point pairs (limit {_fmt(limits.max_sensing_pairs)})",
            by_name["incidence"],
            _sensor_field(config),
        )
    if est.kernel_offsets > limits.max_kernel_offsets:
        factor = config.map.length_scale_factor * config.map.truncate
        field = "map.truncate" if config.map.truncate > 2.5 else "map.length_scale_factor"
        raise refuse(
            "max_kernel_offsets",
            f"kernel cut of {factor:.3g} hinge spacings (map.length_scale_factor × "
            f"map.truncate) tries {_fmt(est.kernel_offsets)} hinge offsets per point "
            f"(limit {_fmt(limits.max_kernel_offsets)})",
            None,
            field,
        )
    if est.steps_per_iteration > limits.max_steps_per_iteration:
        term = by_name["sensing"]
        raise refuse(
            "max_steps_per_iteration",
            f"{_fmt(est.steps_per_iteration)} sensing steps per iteration (limit "
            f"{_fmt(limits.max_steps_per_iteration)})",
            term,
            "planner.step_mm",
        )
    if est.peak_bytes > limits.max_bytes:
        term = est.largest("bytes")
        raise refuse(
            "max_bytes",
            f"estimated peak memory {_fmt(est.peak_bytes / 1e9)} GB (limit "
            f"{_fmt(limits.max_bytes / 1e9)} GB), largest part '{term.name}'",
            term,
            term.fields[0],
        )
    if est.total_ops > limits.max_ops:
        term = est.largest("ops")
        raise refuse(
            "max_ops",
            f"estimated work {_fmt(est.total_ops)} operations (limit {_fmt(limits.max_ops)}), "
            f"largest part '{term.name}'",
            term,
            term.fields[0],
        )
    return est


def _sensor_field(config: EpisodeConfig) -> str:
    """The sensor field most to blame for a large cone: a wide angle, else the depth."""
    return "sensor.half_angle_deg" if config.sensor.half_angle_deg > 60 else "sensor.depth_mm"
