"""Episode configuration: sensor, map and planner parameters, validated on construction.

Configuration travels as frozen dataclasses. :meth:`EpisodeConfig.from_dict` accepts the
JSON form (as the CLI and the REST API send it) and rejects unknown keys, naming them.

Units: every length is in millimetres. The paper's λ = 70 is in centimetre units; its
edge cost ``U = dist + λ / ∫EI`` has ``dist`` in cm and ``∫EI`` in EI·cm, so in mm both
terms scale by 10 and λ becomes 70 · 10 · 10 = 7000.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal

from planner.errors import ConfigError
from planner.sensor import Cone

__all__ = ["METHODS", "EpisodeConfig", "MapConfig", "PlannerConfig", "StopConfig"]

#: Planner names accepted by ``--methods`` and the REST API.
METHODS = (
    "ours",
    "ours-noreplan",
    "straight-line",
    "astar-distance",
    "dijkstra-ei",
    "oracle",
    # Beyond the paper (issue 5): a raster baseline and information-rate planners.
    "boustrophedon",
    "gain-rate",
    "gain-lookahead",
    "gain-hideable",
)


def _positive(name: str, value: float, *, allow_zero: bool = False) -> None:
    ok = isinstance(value, int | float) and math.isfinite(value)
    ok = ok and (value >= 0 if allow_zero else value > 0)
    if not ok:
        what = "a non-negative" if allow_zero else "a positive"
        raise ConfigError(f"{name} must be {what} finite number, got {value!r}")


@dataclass(frozen=True)
class MapConfig:
    """Bayesian Hilbert map settings.

    Attributes
    ----------
    hinges : (int, int, int)
        Hinge lattice shape over the anatomy box (paper: 3468 = 17 × 17 × 12).
    length_scale_factor : float
        RBF length scale ℓ as a multiple of the mean hinge spacing; the kernel is
        ``exp(-‖x − h‖² / (2ℓ²))``.
    truncate : float
        Kernels are cut to zero beyond ``truncate · ℓ`` (sparse features).
    prior_variance : float
        Variance of the zero-mean Gaussian prior on every weight ("large variance").
    update : "coupled" | "diagonal"
        ``coupled``: full sparse precision, mean by preconditioned CG.
        ``diagonal``: the published fast BHM update (each weight on its own).
    em_iterations : int
        Variational EM sweeps per update (Jaakkola–Jordan bound).
    lattice_mm : float
        Spacing of the observation/query lattice the sensor samples and EI is evaluated on.
    cg_rtol : float
        Relative residual at which the coupled update's conjugate gradients stop.
    repeat_observations : bool
        True (the paper): every sensing step's points go to the map, so a point seen by
        k steps counts k times (as weight k). False: a point enters the map once, the
        first time it is seen (a noiseless sensor teaches nothing new the second time);
        then EI at observed points cannot decay by re-sensing, and the global-argmax
        goal can oscillate between two vertices forever.
    """

    hinges: tuple[int, int, int] = (17, 17, 12)
    length_scale_factor: float = 0.8
    truncate: float = 2.0
    prior_variance: float = 10.0
    update: Literal["coupled", "diagonal"] = "coupled"
    em_iterations: int = 2
    lattice_mm: float = 4.0
    cg_rtol: float = 1e-4
    repeat_observations: bool = True

    def __post_init__(self) -> None:
        if len(self.hinges) != 3 or any(int(h) < 2 for h in self.hinges):
            raise ConfigError(f"map.hinges must be three integers >= 2, got {self.hinges!r}")
        object.__setattr__(self, "hinges", tuple(int(h) for h in self.hinges))
        _positive("map.length_scale_factor", self.length_scale_factor)
        _positive("map.truncate", self.truncate)
        _positive("map.prior_variance", self.prior_variance)
        _positive("map.lattice_mm", self.lattice_mm)
        _positive("map.cg_rtol", self.cg_rtol)
        if self.update not in ("coupled", "diagonal"):
            raise ConfigError(f"map.update must be 'coupled' or 'diagonal', got {self.update!r}")
        if not isinstance(self.em_iterations, int) or self.em_iterations < 1:
            raise ConfigError(
                f"map.em_iterations must be an integer >= 1, got {self.em_iterations!r}"
            )


@dataclass(frozen=True)
class PlannerConfig:
    """Path planning settings (paper values as defaults, lengths in mm).

    Attributes
    ----------
    lam : float
        λ of the edge cost ``U = dist + λ · U_EI`` (paper: 70 in cm units = 7000 in mm).
    xi : float
        Exploration parameter ξ of expected improvement (paper: 0.01).
    replan_mm : float
        Replanning threshold: path length executed before the map is updated and the
        path replanned (paper: 6 cm).
    step_mm : float
        Sensing step along executed edges (≈2 mm).
    ei_floor : float
        Zero guard of ``U_EI = 1 / max(∫EI, ei_floor)`` (EI·mm).
    """

    lam: float = 7000.0
    xi: float = 0.01
    replan_mm: float = 60.0
    step_mm: float = 2.0
    ei_floor: float = 1e-6

    def __post_init__(self) -> None:
        _positive("planner.lam", self.lam, allow_zero=True)
        _positive("planner.xi", self.xi, allow_zero=True)
        _positive("planner.replan_mm", self.replan_mm)
        _positive("planner.step_mm", self.step_mm)
        _positive("planner.ei_floor", self.ei_floor)


@dataclass(frozen=True)
class StopConfig:
    """When an episode ends.

    Attributes
    ----------
    rule : "oracle" | "map"
        ``oracle``: stop when ``detection_target`` of the tumor points have been inside a
        sensed cone (the paper's evaluation stop; needs ground truth).
        ``map``: stop when the map says little is left to find (no ground truth).
    detection_target : float
        Fraction of (reachable) tumor points to detect (paper: 0.95).
    max_length_mm : float
        Length budget; an episode that exhausts it ends with ``reached = False``.
    max_iterations : int
        Planning-iteration budget.
    map_residual : float
        Rule ``map``: the expected tumor volume still unobserved on the query lattice,
        ``Σ_{q unobserved} μ(q) · lattice_mm³``, as a fraction of its prior value (every
        point unobserved at μ = ½), must be below this ...
    map_cone : float
        ... and so must the largest expected newly observed volume of a single cone,
        ``max_V Σ_{q ∈ cone(V), unobserved} μ(q) · lattice_mm³``, as a fraction of the
        prior value of a mean cone. Both must hold (set one to 1 to use only the other).
        Defaults (4 %, 5 %) were chosen on synthetic layouts 10–11, outside the
        benchmark's 0–9: they stop gain-rate runs at ≥ 99 % detection.
    map_hideable : float
        ... and so must the *hideable* volume: unobserved tissue that could still hold a
        whole untouched tumor of radius ``min_tumor_radius_mm``
        (:func:`planner.informed.hideable_points`), as a fraction of the query lattice.
        Default 1 (off): the measure is recorded every iteration but does not stop.
        Set it to 0 for the conservative rule "no pocket left that could hide a tumor".
    min_tumor_radius_mm : float
        Smallest tumor (all semi-axes at least this) the hideable measure looks for.
        Default 4 mm, the synthetic generator's smallest semi-axis.
    """

    rule: Literal["oracle", "map"] = "oracle"
    detection_target: float = 0.95
    max_length_mm: float = 6000.0
    max_iterations: int = 400
    map_residual: float = 0.04
    map_cone: float = 0.05
    map_hideable: float = 1.0
    min_tumor_radius_mm: float = 4.0

    def __post_init__(self) -> None:
        if self.rule not in ("oracle", "map"):
            raise ConfigError(f"stop.rule must be 'oracle' or 'map', got {self.rule!r}")
        if not (0 < self.detection_target <= 1):
            raise ConfigError(
                f"stop.detection_target must be in (0, 1], got {self.detection_target!r}"
            )
        _positive("stop.max_length_mm", self.max_length_mm)
        if not isinstance(self.max_iterations, int) or self.max_iterations < 1:
            raise ConfigError(
                f"stop.max_iterations must be an integer >= 1, got {self.max_iterations!r}"
            )
        _positive("stop.min_tumor_radius_mm", self.min_tumor_radius_mm)
        for name in ("map_residual", "map_cone", "map_hideable"):
            value = getattr(self, name)
            ok = isinstance(value, int | float) and math.isfinite(value) and 0 <= value <= 1
            if not ok:
                raise ConfigError(f"stop.{name} must be a fraction in [0, 1], got {value!r}")

    def map_says_done(self, residual: float, best_cone: float, hideable: float = 0.0) -> bool:
        """The ``map`` rule on its measures, each as a fraction of its prior value
        (``hideable`` of the query lattice; a threshold of 1 always passes)."""
        return (
            residual < self.map_residual
            and best_cone < self.map_cone
            and (hideable < self.map_hideable or self.map_hideable >= 1.0)
        )


@dataclass(frozen=True)
class EpisodeConfig:
    """Everything that parameterises one episode besides the scenario, method and start."""

    sensor: Cone = field(default_factory=Cone)
    map: MapConfig = field(default_factory=MapConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    stop: StopConfig = field(default_factory=StopConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> EpisodeConfig:
        """Build from nested dicts; unknown sections or keys raise :class:`ConfigError`."""
        data = dict(data or {})
        sections: dict[str, type] = {
            "sensor": Cone,
            "map": MapConfig,
            "planner": PlannerConfig,
            "stop": StopConfig,
        }
        unknown = set(data) - set(sections)
        if unknown:
            raise ConfigError(
                f"unknown config section(s) {sorted(unknown)}; expected {sorted(sections)}"
            )
        kwargs: dict[str, Any] = {}
        for name, klass in sections.items():
            values = data.get(name) or {}
            if not isinstance(values, dict):
                raise ConfigError(f"config section {name!r} must be an object")
            allowed = {f.name for f in dataclasses.fields(klass)}
            bad = set(values) - allowed
            if bad:
                raise ConfigError(
                    f"unknown key(s) {sorted(bad)} in config section {name!r}; "
                    f"allowed: {sorted(allowed)}"
                )
            if name == "map" and "hinges" in values:
                values = {**values, "hinges": tuple(values["hinges"])}
            try:
                kwargs[name] = klass(**values)
            except TypeError as exc:
                raise ConfigError(f"config section {name!r}: {exc}") from exc
        return cls(**kwargs)

    def replace(self, **sections: Any) -> EpisodeConfig:
        """Copy with some fields of some sections replaced: ``replace(planner={"lam": 0})``."""
        kwargs: dict[str, Any] = {}
        for name, changes in sections.items():
            current = getattr(self, name)
            kwargs[name] = dataclasses.replace(current, **changes)
        return dataclasses.replace(self, **kwargs)
