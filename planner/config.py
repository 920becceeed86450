"""Episode configuration: one schema for results.json, ``--set``, tuning and the REST API.

Configuration travels as frozen pydantic v2 models with strict types and bounds: a
truthy string is not a bool, ``true`` is not a number, NaN and ±Infinity are refused,
and every size that scales the work (hinges, lattice, iterations, depth) has a limit.
:meth:`EpisodeConfig.from_dict` validates the JSON form (as the CLI and the REST API
send it) and raises :class:`~anatomap.planner.errors.ConfigError` naming the field,
e.g. ``map.hinges.0: Input should be less than or equal to 64``. The same models are the
REST job model's ``config`` (so ``/openapi.json`` documents every field with its type,
default and limits) and what results.json records.

Sections: ``sensor``, ``map``, ``planner`` (the paper's method and what every method
shares), ``stop``, and ``methods`` (one sub-section per planner with tunables of its
own, e.g. ``methods.gain_rate.replan_mm``; planners read them from here, never from
class attributes).

Units: every length is in millimetres. The paper's λ = 70 is in centimetre units; its
edge cost ``U = dist + λ / ∫EI`` has ``dist`` in cm and ``∫EI`` in EI·cm, so in mm both
terms scale by 10 and λ becomes 70 · 10 · 10 = 7000.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictInt, ValidationError, field_validator

from anatomap.planner.errors import ConfigError
from anatomap.planner.geometry.cone import Cone

__all__ = [
    "METHODS",
    "PRESETS",
    "REPLAN_FIELDS",
    "BoustrophedonConfig",
    "EpisodeConfig",
    "GainHideableConfig",
    "GainLesionConfig",
    "GainLookaheadConfig",
    "GainRateConfig",
    "MapConfig",
    "MethodsConfig",
    "OracleConfig",
    "PlannerConfig",
    "PriorConfig",
    "SensorConfig",
    "StopConfig",
    "allowed_keys",
    "describe_input",
    "explain_error",
    "format_validation_error",
    "preset",
    "section_model",
]

#: Built-in planner names accepted by ``--methods`` and the REST API (third-party
#: planners add theirs through the ``anatomap.planners`` entry-point group).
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
    "gain-lesion",
)

_SHARED_REPLAN = ("planner", "replan_mm")

#: Built-in method → the config field holding its replanning threshold (a path through
#: the sections); None: the method never replans. A method's own field left null falls
#: back to planner.replan_mm. Read by the work estimate and by ``anatomap tune``.
REPLAN_FIELDS: dict[str, tuple[str, ...] | None] = {
    "ours": _SHARED_REPLAN,
    "ours-noreplan": None,
    "straight-line": _SHARED_REPLAN,
    "astar-distance": _SHARED_REPLAN,
    "dijkstra-ei": _SHARED_REPLAN,
    "oracle": _SHARED_REPLAN,
    "boustrophedon": ("methods", "boustrophedon", "replan_mm"),
    "gain-rate": ("methods", "gain_rate", "replan_mm"),
    "gain-lookahead": ("methods", "gain_lookahead", "replan_mm"),
    "gain-hideable": ("methods", "gain_hideable", "replan_mm"),
    "gain-lesion": ("methods", "gain_lesion", "replan_mm"),
}

#: Largest hinge count of the map (the paper's is 3468 = 17 × 17 × 12): the coupled
#: update's sparse precision and CG scale with it.
MAX_HINGES = 32_768


class _Section(BaseModel):
    """Strict, frozen, closed: unknown keys, coercions and non-finite floats are errors.

    Constructed directly (``MapConfig(hinges=...)``) a section raises pydantic's
    ``ValidationError`` (a ``ValueError``); :meth:`EpisodeConfig.from_dict` and
    :meth:`EpisodeConfig.replace` turn it into :class:`ConfigError` naming the field.
    """

    model_config = ConfigDict(
        strict=True, extra="forbid", frozen=True, allow_inf_nan=False, validate_default=True
    )


def _mm(default: float, lo: float, hi: float, doc: str) -> Any:
    """A length field in (lo, hi] mm."""
    return Field(default, gt=lo, le=hi, description=doc)


#: One axis of the hinge lattice.
_HingeCount = Annotated[StrictInt, Field(ge=2, le=64)]


class SensorConfig(_Section):
    """The cone sensor (see :class:`~anatomap.planner.geometry.cone.Cone`): apex at the
    probe, axis along the inward normal. Defaults resemble a laparoscopic ultrasound
    probe's field of view (a 58 mm footprint at full depth)."""

    depth_mm: float = Field(
        50.0, ge=1.0, le=200.0, description="Axial reach of the sensor from the apex (mm)."
    )
    half_angle_deg: float = Field(
        30.0, ge=1.0, lt=90.0, description="Half of the opening angle (degrees)."
    )

    miss_rate_surface: float = Field(
        0.0,
        ge=0.0,
        lt=1.0,
        description="Probability that a tumor point at the apex (depth 0) reads healthy; "
        "interpolated linearly over depth to miss_rate_deep at depth_mm (0: noiseless).",
    )
    miss_rate_deep: float = Field(
        0.0,
        ge=0.0,
        lt=1.0,
        description="Probability that a tumor point at the full depth depth_mm reads healthy.",
    )
    false_positive_rate: float = Field(
        0.0, ge=0.0, lt=1.0, description="Probability that a healthy point reads tumor."
    )
    lateral_falloff: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="Loss of detection towards the cone's edge: a tumor point at lateral "
        "fraction r (distance from the axis / the cone's radius at its depth, 0..1) is "
        "detected with probability (1 − miss(depth)) · (1 − lateral_falloff · r²).",
    )

    cell_labels: Literal["centre", "any"] = Field(
        "centre",
        description="What a lattice point reads: centre: the tissue at the point itself; "
        "any: tumor when any tumor tissue lies in its cell (the cube of side map.lattice_mm "
        "around it), as a sensor of the lattice's resolution images a lesion smaller than "
        "a cell (partial volume) instead of missing it between points.",
    )

    @property
    def noisy(self) -> bool:
        """Whether readings are drawn (any rate or the falloff non-zero)."""
        return (
            self.miss_rate_surface > 0
            or self.miss_rate_deep > 0
            or self.false_positive_rate > 0
            or self.lateral_falloff > 0
        )

    @property
    def tan_half_angle(self) -> float:
        return math.tan(math.radians(self.half_angle_deg))

    def cone(self) -> Cone:
        """The sensor geometry these settings describe."""
        return Cone(depth_mm=self.depth_mm, half_angle_deg=self.half_angle_deg)


class MapConfig(_Section):
    """Bayesian Hilbert map settings."""

    hinges: Annotated[tuple[_HingeCount, _HingeCount, _HingeCount], Field(strict=False)] = Field(
        (17, 17, 12),
        description="Hinge lattice shape over the anatomy box (paper: 3468 = 17 × 17 × 12); "
        f"each axis 2..64, at most {MAX_HINGES} hinges in all.",
    )
    hinge_layout: Literal["as-given", "isotropic"] = Field(
        "as-given",
        description="as-given: the lattice has the shape map.hinges; isotropic: as many "
        "hinges as map.hinges has in all (at most), spread over the anatomy box at one "
        "spacing on every axis (each axis 2..64), so a box that is thin along one axis "
        "does not get its densest hinges there.",
    )
    length_scale_factor: float = Field(
        0.8,
        gt=0.0,
        le=10.0,
        description="RBF length scale ℓ as a multiple of the mean hinge spacing; the kernel "
        "is exp(-‖x − h‖² / (2ℓ²)).",
    )
    truncate: float = Field(
        2.0, gt=0.0, le=5.0, description="Kernels are cut to zero beyond truncate · ℓ."
    )
    prior_variance: float = Field(
        10.0, gt=0.0, le=1e6, description="Variance of the Gaussian weight prior."
    )
    prior_mean: float = Field(
        0.0,
        ge=-5.0,
        le=5.0,
        description="Mean of every weight's Gaussian prior (logit units per hinge). 0 (the "
        "paper): tissue far from any data is at ½. Negative: unsensed tissue starts below ½ "
        "(the features at a point sum to about 6 at the default lattice, so −0.5 is a "
        "logit of about −3).",
    )
    update: Literal["coupled", "diagonal"] = Field(
        "coupled",
        description="coupled: full sparse precision, mean by preconditioned CG; diagonal: "
        "the published fast BHM update (each weight on its own).",
    )
    em_iterations: int = Field(
        2, ge=1, le=20, description="Variational EM sweeps per update (Jaakkola–Jordan)."
    )
    lattice_mm: float = Field(
        4.0,
        ge=1.0,
        le=50.0,
        description="Spacing of the observation/query lattice the sensor samples and EI is "
        "evaluated on (mm).",
    )
    cg_rtol: float = Field(
        1e-4, gt=0.0, le=1.0, description="Relative residual at which CG stops (coupled)."
    )
    scope: Literal["local", "global"] = Field(
        "local",
        description="local: an update re-optimises only the weights of the hinges the new "
        "data touch (plus halo rings), the cost following the data; global: every weight "
        "(the original solver; the paper preset).",
    )
    halo: int = Field(
        0, ge=0, le=4, description="Rings of grid neighbours a local update adds to its block."
    )
    repeat_observations: bool = Field(
        True,
        description="Under evidence=per-look only. True (the paper): every sensing step's "
        "points go to the map, so a point seen by k steps counts k times (as weight k). "
        "False: a point enters the map once with weight 1, the first time it is seen; EI at "
        "observed points then cannot decay by re-sensing and the global-argmax goal can "
        "oscillate.",
    )

    evidence: Literal["per-look", "per-point", "per-mm"] = Field(
        "per-point",
        description="Observation model. per-look (the paper, preset paper): every look at a "
        "lattice point counts once (weight k after k looks, so the evidence scales with "
        "1/planner.step_mm; repeat_observations=false: once ever). per-point (default): a "
        "noiseless sensor enters each point once, at first sight, with weight "
        "evidence_weight; a noisy sensor's looks are weighed per mm of travel as in per-mm. "
        "per-mm: every look carries weight planner.step_mm / reference_step_mm (evidence "
        "per mm of travel, independent of the step).",
    )
    evidence_weight: float = Field(
        25.0,
        gt=0.0,
        le=1000.0,
        description="Weight of a point's one observation under evidence=per-point with a "
        "noiseless sensor (the median number of 2 mm looks an observed point got under "
        "per-look, measured on synthetic layouts).",
    )
    positive_weight: float = Field(
        1.0,
        ge=1.0,
        le=100.0,
        description="Class weight of tumor evidence: a look's weight is multiplied by "
        "1 + (positive_weight − 1) · y for its soft label y (a noiseless tumor reading: "
        "positive_weight; a healthy one: 1). Tumor tissue is ~1 % of an organ, and the "
        "kernel smoothing of a logistic map lets a small lesion's few tumor readings be "
        "outvoted by the healthy ones around it (a lesion read as tumor at every lattice "
        "point can stay at occupancy 0.02–0.10); weighting the rare class is the usual "
        "remedy of imbalanced logistic regression. 1: unweighted (the paper).",
    )
    reference_step_mm: float = Field(
        2.0,
        gt=0.0,
        le=50.0,
        description="The step at which one look weighs 1 under per-mm (and a noisy sensor's "
        "per-point): weight per look = planner.step_mm / reference_step_mm (mm / mm).",
    )

    def lattice_shape(self, extent_mm: tuple[float, float, float]) -> tuple[int, int, int]:
        """The hinge lattice's shape over a box of these edge lengths: ``hinges``, or under
        ``hinge_layout = isotropic`` the largest shape with one spacing on every axis and
        at most ``prod(hinges)`` hinges (each axis 2..64), found by growing the spacing."""
        given = (int(self.hinges[0]), int(self.hinges[1]), int(self.hinges[2]))
        if self.hinge_layout == "as-given":
            return given
        # Non-finite or non-positive extents (never a valid box) count as degenerate axes.
        ext = [min(float(e), 1e9) if math.isfinite(float(e)) and e > 0 else 1e-9 for e in extent_mm]
        total = math.prod(given)
        s = (math.prod(ext) / total) ** (1.0 / 3.0) * 0.8  # starts below the answer
        while True:
            shape = [int(min(64, max(2, round(e / s) + 1))) for e in ext]
            if math.prod(shape) <= total:
                return (shape[0], shape[1], shape[2])
            s *= 1.01

    @field_validator("hinges")
    @classmethod
    def _hinge_total(cls, hinges: tuple[int, int, int]) -> tuple[int, int, int]:
        n = math.prod(hinges)
        if n > MAX_HINGES:
            raise ValueError(f"{list(hinges)} make {n} hinges, more than {MAX_HINGES}")
        return hinges


class PlannerConfig(_Section):
    """Path planning settings of the paper's method (paper values, lengths in mm); the
    baselines share them. Planners beyond the paper have their own ``methods`` section."""

    lam: float = Field(
        7000.0,
        ge=0.0,
        le=1e12,
        description="λ of the edge cost U = dist + λ · U_EI (paper: 70 in cm units = 7000 in mm).",
    )
    ei_cost: Literal["integral", "length"] = Field(
        "integral",
        description="Form of the EI term: integral (the paper) λ / ∫_E EI, λ in EI·mm², "
        "which scales with the graph's resolution (k² when an edge is split in k); length "
        "λ · |E| / mean EI on E, additive along a path, λ in EI (≈ λ_integral / |E|²).",
    )
    xi: float = Field(0.01, ge=0.0, le=1.0, description="Exploration parameter ξ of EI.")
    ei_occupancy: Literal["posterior", "against-prior"] = Field(
        "posterior",
        description="The occupancy EI scores: posterior (the paper), the map's; "
        "against-prior, the map's odds against its own prior (map.prior_mean), i.e. ½ "
        "where nothing is known whatever the prior. The identity under the zero-mean prior.",
    )
    replan_mm: float = _mm(
        60.0,
        0.0,
        100_000.0,
        "Replanning threshold: path length executed before the map is updated and the path "
        "replanned (paper: 6 cm). Used by the paper's method, its replanning baselines and "
        "the oracle; boustrophedon when its own replan_mm is null.",
    )
    step_mm: float = Field(
        2.0, ge=0.1, le=50.0, description="Sensing step along executed edges (mm)."
    )
    ei_floor: float = Field(
        1e-6, gt=0.0, le=1.0, description="Zero guard of U_EI = 1 / max(∫EI, ei_floor) (EI·mm)."
    )


class StopConfig(_Section):
    """When an episode ends (see :mod:`anatomap.planner.stopping`)."""

    rule: Literal["oracle", "map"] = Field(
        "oracle",
        description="oracle: stop when detection_target of the tumor points have been inside "
        "a sensed cone (the paper's evaluation stop; needs ground truth). map: stop when the "
        "map says little is left to find (no ground truth).",
    )
    detection_target: float = Field(
        0.95, gt=0.0, le=1.0, description="Fraction of reachable tumor points to detect."
    )
    max_length_mm: float = _mm(
        6000.0, 0.0, 100_000.0, "Length budget; an episode that exhausts it is not reached."
    )
    max_iterations: int = Field(400, ge=1, le=5000, description="Planning-iteration budget.")
    map_residual: float = Field(
        0.04,
        ge=0.0,
        le=1.0,
        description="Rule map: expected tumor volume still unobserved, as a fraction of its "
        "prior value, must be below this ...",
    )
    map_cone: float = Field(
        0.05,
        ge=0.0,
        le=1.0,
        description="... and so must the best single cone's expected new volume, as a fraction "
        "of a mean cone's prior value (defaults chosen on synthetic layouts 10–11).",
    )
    map_hideable: float = Field(
        1.0,
        ge=0.0,
        le=1.0,
        description="... and so must the hideable volume (tissue that could hold a whole "
        "untouched tumor of min_tumor_radius_mm) as a fraction of the lattice; 1 = off.",
    )
    min_tumor_radius_mm: float = _mm(
        4.0, 0.0, 50.0, "Smallest tumor radius the hideable measure looks for (mm)."
    )

    def map_says_done(self, residual: float, best_cone: float, hideable: float = 0.0) -> bool:
        """The ``map`` rule on its measures, each as a fraction of its prior value
        (``hideable`` of the query lattice; a threshold of 1 always passes)."""
        return (
            residual < self.map_residual
            and best_cone < self.map_cone
            and (hideable < self.map_hideable or self.map_hideable >= 1.0)
        )


class OracleConfig(_Section):
    """``oracle``: greedy cover of the undetected tumor points by vertex cones."""

    offset_mm: float = Field(
        10.0,
        ge=0.0,
        le=1000.0,
        description="c in newly covered points / (path length + c), so near-zero distances "
        "do not dominate (mm).",
    )


class BoustrophedonConfig(_Section):
    """``boustrophedon``: lawn-mower sweep of the workspace grid, no map in the loop."""

    depth_fraction: float = Field(
        0.6,
        gt=0.0,
        le=1.0,
        description="Depth d = depth_fraction · sensor depth whose footprint sets the first "
        "pass's line spacing 2 · r(d) · overlap.",
    )
    overlap: float = Field(0.9, gt=0.0, le=1.0, description="Line-spacing margin (< 1: overlap).")
    replan_mm: float | None = Field(
        None,
        gt=0.0,
        le=100_000.0,
        description="Chunk length between map updates (mm); null: planner.replan_mm.",
    )


class GainRateConfig(_Section):
    """``gain-rate``: goal by expected new tumor volume per unit distance."""

    replan_mm: float = _mm(
        30.0, 0.0, 100_000.0, "Map update and goal re-choice every replan_mm of path (mm)."
    )
    offset_mm: float = Field(
        10.0, ge=0.0, le=1000.0, description="c in gain / (distance + c) (mm)."
    )
    candidates: int = Field(
        24, ge=1, le=1000, description="Vertices re-scored by their whole path's gain."
    )
    base_rate: float = Field(
        0.01,
        gt=0.0,
        lt=1.0,
        description="Prior tumor fraction ρ of unexplored tissue (replaces the map's prior "
        "odds 1:1).",
    )
    path_cost: Literal["shortest", "ei"] = Field(
        "shortest", description="shortest surface path, or the paper's dist + λ U_EI."
    )
    weight: Literal["mass", "ei"] = Field(
        "mass",
        description="mass: calibrated occupancy of unsensed points; ei: their summed EI.",
    )


class GainLookaheadConfig(GainRateConfig):
    """``gain-lookahead``: ``gain-rate`` with a two-goal lookahead."""

    replan_mm: float = _mm(10.0, 0.0, 100_000.0, "Replanning distance (mm).")
    first_k: int = Field(8, ge=1, le=100, description="First goals scored by their best pair.")
    second_k: int = Field(8, ge=1, le=100, description="Second goals tried per first goal.")
    hideable: bool = Field(
        False,
        description="Value only tissue that could hide a tumor or shows evidence "
        "(gain-hideable's weights) in the lookahead.",
    )
    evidence: float = Field(
        2.0, gt=0.0, le=1000.0, description="As methods.gain_hideable.evidence (with hideable)."
    )


class GainHideableConfig(GainRateConfig):
    """``gain-hideable``: ``gain-rate`` valuing only tissue that could hide a tumor."""

    replan_mm: float = _mm(20.0, 0.0, 100_000.0, "Replanning distance (mm).")
    evidence: float = Field(
        2.0,
        gt=0.0,
        le=1000.0,
        description="μ' > evidence · ρ counts as evidence of tumor (likelihood ratio ≳ 2).",
    )


class GainLesionConfig(GainLookaheadConfig):
    """``gain-lesion``: ``gain-lookahead`` that also values tissue next to tumor readings."""

    evidence_radius_mm: float = Field(
        8.0,
        ge=0.0,
        le=30.0,
        description="Unsensed lattice points within this distance of a point whose readings "
        "say tumor count as likely tumor (the rest of a found lesion), mm.",
    )
    evidence_probability: float = Field(
        0.5,
        ge=0.0,
        le=1.0,
        description="Tumor probability given to those points (at least; the map's own "
        "calibrated occupancy where higher).",
    )
    floor: Literal["off", "all", "hideable"] = Field(
        "all",
        description="Value unsensed points at least at base_rate, as if the map had not "
        "seen their neighbours (its smooth occupancy cannot rule out a lesion smaller than "
        "its length scale): all of them, or those that could hide a whole untouched tumor "
        "of stop.min_tumor_radius_mm (PlanContext.hideable); off: the map's value.",
    )
    map_positive_probability: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="Unsensed lattice points the map itself rates as more likely tumor than "
        "not (occupancy > 1/2, e.g. the map's extrapolation around a found lesion) count "
        "at least this tumor probability; 0: off (their calibrated occupancy).",
    )
    map_prior_mean: float | None = Field(
        -1.0,
        ge=-5.0,
        le=5.0,
        description="This planner's map.prior_mean (the mean of every weight's prior) with "
        "the noiseless sensor: tumor is rare, so its episodes' map starts unexplored tissue "
        "below ½ (−1: about 0.15 at the default lattice) instead of the paper's ½; null: "
        "the run's map.prior_mean. A noisy sensor uses noisy_map_prior_mean instead.",
    )
    noisy_map_prior_mean: float | None = Field(
        None,
        ge=-5.0,
        le=5.0,
        description="This planner's map.prior_mean with a noisy sensor (sensor.miss_rate_* or "
        "false_positive_rate above 0); null: the run's map.prior_mean. Under noise the E-step "
        "weighs each reading by the map's odds, so a rare-tumor prior lets missed echoes "
        "erase small lesions.",
    )
    found_lesion_diameter_mm: float | None = Field(
        None,
        gt=0.0,
        le=100.0,
        description="Value the unsensed rest of each found lesion (its tumor readings, "
        "linked as 26-neighbours on the lattice) as the rest of a lesion of this diameter: "
        "the weights of the points within evidence_radius_mm of its readings × min("
        "found_lesion_max_scale, V_ref / V_read), V_read the readings' count × lattice "
        "volume (the detection measure counts lesions alike, not by volume, as "
        "prior.lesion_reference_diameter_mm does for the CT's lesions); null (the "
        "default): by volume. 20 was chosen on phantoms-dev with the CT prior and did not "
        "carry over to the held-out phantom suites (docs/results/sensing, stop 25).",
    )
    found_lesion_max_scale: float = Field(
        100.0,
        ge=1.0,
        le=1000.0,
        description="Cap of that factor: a lesion read at one lattice point counts at most "
        "this many times its volume.",
    )
    visibility_exponent: float = Field(
        0.0,
        ge=0.0,
        le=4.0,
        description="Weight each unsensed point by (median cone count / its cone count)^a: "
        "tissue few poses can see (shallow, or at the reach's edge) is worth more where it "
        "can be seen, before the probe leaves it behind; 0: off.",
    )

    @field_validator("weight")
    @classmethod
    def _mass_only(cls, weight: str) -> str:
        if weight != "mass":
            raise ValueError(
                "gain-lesion values the occupancy mass of unsensed tissue; 'ei' is a "
                "variant of gain-rate only"
            )
        return weight


class MethodsConfig(_Section):
    """Tunables of the planners that have their own (section name = method name with
    ``_`` for ``-``)."""

    oracle: OracleConfig = Field(default_factory=OracleConfig)
    boustrophedon: BoustrophedonConfig = Field(default_factory=BoustrophedonConfig)
    gain_rate: GainRateConfig = Field(default_factory=GainRateConfig)
    gain_lookahead: GainLookaheadConfig = Field(default_factory=GainLookaheadConfig)
    gain_hideable: GainHideableConfig = Field(default_factory=GainHideableConfig)
    gain_lesion: GainLesionConfig = Field(default_factory=GainLesionConfig)


class PriorConfig(_Section):
    """A pre-operative CT prior (see :mod:`anatomap.planner.prior`): the scenario's tumors
    as a registered CT would show them, fitted into the map before the first look."""

    source: Literal["none", "ct"] = Field(
        "none", description="none: the map starts from nothing (the paper); ct: a CT prior."
    )
    registration_sigma_mm: float = Field(
        5.0,
        ge=0.0,
        le=100.0,
        description="RMS over the organ of the CT-to-patient displacement (rigid offset plus "
        "a smooth random field), mm; drawn per trial.",
    )
    rigid_fraction: float = Field(
        0.5,
        ge=0.0,
        le=1.0,
        description="Share of the displacement's mean square that is a rigid offset (the "
        "rest is the smooth deformation field).",
    )
    deformation_length_mm: float = Field(
        40.0, gt=0.0, le=1000.0, description="Correlation length of the deformation field (mm)."
    )
    min_detectable_diameter_mm: float = Field(
        10.0,
        ge=0.0,
        le=200.0,
        description="Lesions with a smaller equivalent diameter are dropped from the CT with "
        "probability small_lesion_miss (mm).",
    )
    small_lesion_miss: float = Field(
        0.5, ge=0.0, le=1.0, description="Probability that the CT misses a small lesion."
    )
    false_lesions: int = Field(
        0, ge=0, le=20, description="Extra blobs the CT shows where there is no tumor."
    )
    false_lesion_diameter_mm: float = Field(
        10.0, gt=0.0, le=100.0, description="Diameter of each false blob (mm)."
    )
    confidence: float = Field(
        4.0,
        gt=0.0,
        le=1000.0,
        description="Weight of the CT's soft labels in the map, in looks of the noiseless "
        "sensor (per-look units: 25 ≈ one pass of a 2 mm step; chosen on synthetic-dev).",
    )
    base_rate: float = Field(
        0.01,
        gt=0.0,
        lt=0.5,
        description="Tumor fraction ρ of unexplored tissue: the CT's probability b enters "
        "the map as the soft label σ(logit b − logit ρ) (b = ρ: ½, no information).",
    )
    min_probability: float = Field(
        0.2,
        gt=0.0,
        lt=1.0,
        description="Lattice points whose CT tumor probability (after the blur) exceeds this "
        "receive a pseudo-observation; the rest keep the map's uninformed prior.",
    )
    relative_probability: float = Field(
        0.5,
        ge=0.0,
        lt=1.0,
        description="Also give a pseudo-observation to a lattice point whose CT probability "
        "exceeds this fraction of the highest within twice the blur (and the base rate): the "
        "blurred peak of a lesion smaller than about twice the blur is under min_probability, "
        "so without this such a lesion, shown by the CT, does not reach the map. 0: off.",
    )
    negative_rate: float | None = Field(
        None,
        gt=0.0,
        lt=0.5,
        description="Tumor probability of tissue the CT shows as healthy (it misses small "
        "lesions): its lattice points enter the map with the soft label σ(logit "
        "negative_rate − logit base_rate); null: they keep the map's uninformed prior.",
    )
    blur_mm: float | None = Field(
        None,
        ge=0.0,
        le=100.0,
        description="Gaussian blur of the CT's occupancy before it is fitted (the expected "
        "registration error), mm; null: registration_sigma_mm.",
    )
    lesion_register: bool = Field(
        True,
        description="Also keep the CT's lesions as objects (anatomap.planner.mapping."
        "ct_lesions): where each could be given registration_sigma_mm, ruled out where "
        "the probe has read healthy, dropped once a reading finds it; planners that use "
        "it (gain-lesion) value its unsensed candidates at their value. false: the CT "
        "reaches the planners only through the map's pseudo-observations.",
    )
    lesion_existence: float = Field(
        0.9,
        ge=0.0,
        le=1.0,
        description="Probability that a lesion the CT shows is there (the register's prior).",
    )
    lesion_reference_diameter_mm: float | None = Field(
        20.0,
        gt=0.0,
        le=100.0,
        description="The register values each CT lesion as much as a lesion of this "
        "diameter (the detection measure counts lesions alike, not by volume): a 7 mm "
        "lesion's candidates count (20/7)³ ≈ 23× their probability; null: by probability.",
    )


_SECTIONS = ("sensor", "map", "planner", "stop", "methods", "prior")


class EpisodeConfig(_Section):
    """Everything that parameterises one episode besides the scenario, method and start."""

    sensor: SensorConfig = Field(default_factory=SensorConfig)
    map: MapConfig = Field(default_factory=MapConfig)
    planner: PlannerConfig = Field(default_factory=PlannerConfig)
    stop: StopConfig = Field(default_factory=StopConfig)
    methods: MethodsConfig = Field(default_factory=MethodsConfig)
    prior: PriorConfig = Field(default_factory=PriorConfig)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (tuples as lists), as results.json records it."""
        return self.model_dump(mode="json")

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> EpisodeConfig:
        """Validate the JSON form; any error raises :class:`ConfigError` naming the field."""
        if data is not None and not isinstance(data, dict):
            raise ConfigError(f"config must be an object, got {type(data).__name__}")
        try:
            return cls.model_validate(data or {})
        except ValidationError as exc:
            raise ConfigError(format_validation_error(exc)) from None

    def overlay(self, data: dict[str, Any]) -> EpisodeConfig:
        """This config with the JSON form ``data`` laid over it (fields ``data`` omits
        keep this config's values), validated as :meth:`from_dict` validates."""
        if not isinstance(data, dict):
            raise ConfigError(f"config must be an object, got {type(data).__name__}")
        return EpisodeConfig.from_dict(_merge(self.to_dict(), data))

    def replace(self, **sections: Any) -> EpisodeConfig:
        """Copy with some fields of some sections replaced, validated:
        ``replace(planner={"lam": 0})``, ``replace(methods={"gain_rate": {"replan_mm": 20}})``."""
        data = self.to_dict()
        for name, changes in sections.items():
            if name not in _SECTIONS:
                raise ConfigError(f"unknown config section {name!r}; expected {list(_SECTIONS)}")
            data[name] = _merge(data[name], dict(changes))
        return EpisodeConfig.from_dict(data)


#: Named configurations (``--preset NAME``, ``preset(NAME)``): sections of changes
#: applied to the defaults.
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    # The first version's numbers (published tables, the phantom gate before issue 10):
    # every weight of the map re-solved at each update.
    # The paper's observation model: every look counts (evidence ∝ 1 / step).
    "paper": {"map": {"scope": "global", "evidence": "per-look"}},
}


def preset(name: str, **sections: Any) -> EpisodeConfig:
    """The configuration of preset ``name`` (see :data:`PRESETS`), with further
    ``sections`` of changes as :meth:`EpisodeConfig.replace` takes them."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    cfg = EpisodeConfig().replace(**PRESETS[name])
    return cfg.replace(**sections) if sections else cfg


def _merge(base: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in changes.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = list(v) if isinstance(v, tuple) else v
    return out


def format_validation_error(exc: ValidationError) -> str:
    """One line per error: ``section.field: message (got value)``; values that cannot be
    shown safely (huge, non-finite, unprintable) are summarised by type."""
    parts = []
    for err in exc.errors(include_url=False):
        loc = ".".join(str(x) for x in err["loc"]) or "config"
        msg, shown = explain_error(err, err["loc"])
        parts.append(f"{loc}: {msg}{shown}")
    return "; ".join(parts)


def explain_error(
    err: Mapping[str, Any],
    loc: Sequence[Any],
    *,
    model: type[BaseModel] | None = EpisodeConfig,
    top: str = "config section",
) -> tuple[str, str]:
    """``(message, shown input)`` of one pydantic error at ``loc`` (a path inside
    ``model``): an unknown key lists the allowed ones (``top`` names a first-level key)
    and shows no input, a value error loses pydantic's prefix, other inputs are shown
    as :func:`describe_input` allows. Shared by :class:`ConfigError` messages and the
    service's 422 bodies."""
    kind = err.get("type")
    if kind == "extra_forbidden":
        allowed = allowed_keys(model, loc[:-1])
        what = top if len(loc) <= 1 else "key"
        return f"unknown {what}" + (f"; allowed: {', '.join(allowed)}" if allowed else ""), ""
    msg = str(err.get("msg", "invalid"))
    if kind == "value_error":
        msg = msg.removeprefix("Value error, ")
    return msg, describe_input(err.get("input"))


def section_model(annotation: Any) -> type[BaseModel] | None:
    """The model class a field's annotation names, or None for a plain value."""
    ok = isinstance(annotation, type) and issubclass(annotation, BaseModel)
    return annotation if ok else None


def allowed_keys(model: type[BaseModel] | None, path: Sequence[Any]) -> list[str]:
    """The field names of the (nested) section of ``model`` at ``path`` ([] if none)."""
    for part in path:
        field = model.model_fields.get(part) if model and isinstance(part, str) else None
        model = section_model(getattr(field, "annotation", None))
    return list(model.model_fields) if model is not None else []


def describe_input(value: Any) -> str:
    """`` (got VALUE)`` for a short scalar input, escaped to ASCII; containers give "",
    long or unprintable values only their type (never echo raw input)."""
    if isinstance(value, dict | list | tuple) or value is None:
        return ""
    if isinstance(value, float) and not math.isfinite(value):
        return f" (got {value})"
    if not isinstance(value, str | int | float | bool):
        return f" (got a {type(value).__name__})"
    try:
        text = repr(value)
    except ValueError:  # an int too long to print
        return f" (got a {type(value).__name__})"
    if len(text) > 60:
        return f" (got a {type(value).__name__} of {len(text)} characters)"
    return f" (got {text.encode('ascii', 'backslashreplace').decode()})"
