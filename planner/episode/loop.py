"""The episode loop (Algorithm 1 of the paper): sense, update the map, plan, execute.

1. The probe starts at a vertex (given, or drawn from ``seed``) and senses there.
2. Each iteration (:meth:`Episode.plan`, then :meth:`Episode.advance` in simulation or
   :meth:`Episode.observe` with a robot's report): update the Bayesian Hilbert map with
   the lattice points sensed since the last update (their readings as soft labels,
   weighted by ``map.evidence``: see :meth:`Episode.look_weights`); evaluate EI on the
   query lattice and the vertex values ``g``; the planner picks a goal and a path; the
   probe executes it, sensing every ``step_mm`` along each edge and at each vertex, until
   ``replan_mm`` have been travelled (or the path ends, for planners that do not
   replan).
3. The episode stops when ``detection_target`` of the reachable tumor points have been
   inside a sensed cone (checked at every sensing step, so the arc length is the one at
   the crossing), or when the length or iteration budget runs out (``reached=False``).

Everything is deterministic given the scenario, method, config, start vertex and seed.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.errors import ConfigError
from anatomap.planner.kernels import csc_columns_matvec, first_looks
from anatomap.planner.mapping.acquisition import expected_improvement, vertex_values
from anatomap.planner.mapping.ct_lesions import LesionRegister
from anatomap.planner.mapping.information import calibrate, unobserved_weights
from anatomap.planner.metrics import auprc
from anatomap.planner.planning import PlanContext, Planner, make_planner
from anatomap.planner.planning.base import GroundTruth, TruthPlanner, map_config_for
from anatomap.planner.scenario import Scenario
from anatomap.planner.sensing.prior import CtPrior, ct_prior, prior_rng
from anatomap.planner.sensing.world import SensingResult, World, build_world
from anatomap.planner.stopping import hideable_points, prior_stop_measures

__all__ = [
    "Deviation",
    "Episode",
    "EpisodeCancelled",
    "EpisodeResult",
    "IterationRecord",
    "IterationView",
    "Segment",
    "open_episode",
    "run_episode",
    "start_vertex_for",
]


#: Stream tag of the sensor's per-trial RNG (``default_rng([seed, _SENSOR_STREAM])``).
_SENSOR_STREAM = 0x5E45


class EpisodeCancelled(Exception):
    """Raised by :func:`run_episode` when ``should_cancel()`` returned True."""


@dataclass
class IterationRecord:
    """One planning iteration. Lengths in mm, times in ms."""

    iteration: int
    arc_length_mm: float
    detection_fraction: float
    max_ei: float
    goal_vertex: int
    segment: list[int]
    map_update_ms: float
    ei_ms: float
    vertex_values_ms: float
    search_ms: float
    sensing_ms: float
    new_points: int
    #: Stop-rule and hideable measures (ms).
    stop_ms: float = 0.0
    #: Expected tumor volume still unobserved on the lattice, Σ μ v_q (mm³; map stop rule).
    residual_mm3: float = float("nan")
    #: Largest expected newly observed tumor volume of one cone (mm³; map stop rule).
    best_cone_mm3: float = float("nan")
    #: Unobserved volume that could still hide a whole untouched tumor (mm³; see
    #: :func:`anatomap.planner.stopping.hideable_points`).
    hideable_mm3: float = float("nan")


@dataclass
class IterationView:
    """What ``on_iteration`` callbacks see after each iteration (arrays are read-only views)."""

    record: IterationRecord
    query_points_mm: NDArray[np.float64]
    occupancy: NDArray[np.float64]
    ei: NDArray[np.float64]
    probe_position_mm: NDArray[np.float64]
    probe_normal: NDArray[np.float64]
    path_positions_mm: NDArray[np.float64]
    #: The looks since the last map update (this iteration's sensing): the lattice points
    #: seen and the mean reading P(tumor | reading) of their looks.
    readings_points_mm: NDArray[np.float64] | None = None
    readings: NDArray[np.float64] | None = None
    #: (Q,) the probability that a CT lesion not yet found covers each lattice point
    #: (the CT lesion register; None without one).
    ct_lesion_probability: NDArray[np.float64] | None = None


@dataclass
class EpisodeResult:
    """Outcome of one episode (JSON-able via :meth:`to_dict`)."""

    scenario_id: str
    method: str
    start_vertex: int
    seed: int
    reached: bool
    stop_reason: str
    arc_length_mm: float
    total_length_mm: float
    iterations: int
    detection_fraction: float
    reachable_fraction: float
    auprc: float
    positive_rate: float
    path: list[int]
    path_positions_mm: list[list[float]]
    detection_curve: list[list[float]]
    timings: dict[str, float]
    records: list[IterationRecord] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)
    #: Final occupancy mean at the scenario's evaluation points (not serialised).
    eval_occupancy: NDArray[np.float64] | None = field(default=None, repr=False)
    #: Stop rule in force; under ``map`` the episode runs past the detection target.
    stop_rule: str = "oracle"
    #: Whether the detection target was crossed (``arc_length_mm`` is then its length).
    crossed_target: bool = False
    #: Per lesion (scenario tumor) at the stop: ``index``, ``diameter_mm``, ``found``
    #: (occupancy > ½ on ≥ half its points), ``found_arc_mm`` (arc length of the map
    #: update that first found it; None if not found at the stop), ``localisation_error_mm``
    #: (occupancy-weighted centroid within 20 mm against the true one; NaN: nothing above
    #: ½), ``occupied_fraction``, ``reachable_fraction``, ``prior_shown`` (None: no prior).
    lesions: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("eval_occupancy", None)
        return d


@dataclass
class Segment:
    """The path a planning iteration asks the probe to travel next.

    ``vertices`` is the planner's path cut where execution stops (the replanning
    budget, the length budget; the probe's own vertex first); ``steps[e]`` is the
    number of sensing poses along edge ``e`` (``vertices[e] → vertices[e+1]``), at
    ``t = 1/n … 1`` of it. ``stuck``: the planner found no path (the iteration ends the
    episode).
    """

    iteration: int
    goal: int
    vertices: list[int]
    steps: list[int]
    stuck: bool = False

    def poses(self, world: World) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray]:
        """The sensing poses in order: apexes (P, 3) mm, unit axes (P, 3) and each
        pose's edge index (P,), interpolated as the simulated sensor interpolates them."""
        apexes, axes, edge = [], [], []
        for e, ((u, v), n) in enumerate(
            zip(itertools.pairwise(self.vertices), self.steps, strict=True)
        ):
            ap, ax = world.edge_pose_geometry(u, v, n)
            apexes.append(ap)
            axes.append(ax)
            edge.append(np.full(n, e, dtype=np.int64))
        if not apexes:
            z = np.zeros((0, 3))
            return z, z.copy(), np.zeros(0, dtype=np.int64)
        return np.concatenate(apexes), np.concatenate(axes), np.concatenate(edge)

    @property
    def n_poses(self) -> int:
        return int(sum(self.steps))


@dataclass
class Deviation:
    """The probe left the plan: it is at ``position_mm``, nearest workspace vertex
    ``vertex``, where it sensed ``reading`` (one pose; None: nothing)."""

    vertex: int
    position_mm: NDArray[np.float64]
    reading: SensingResult | None = None


def _poses_result(poses: list[SensingResult]) -> SensingResult:
    """One result for consecutive one-pose reports: their looks in order, each pose's
    detections, and their readings (None unless every pose reported its own)."""
    readings = None
    if all(r.readings is not None for r in poses):
        readings = np.concatenate([np.asarray(r.readings, dtype=np.float64) for r in poses])
    return SensingResult(
        observed=np.concatenate([r.observed for r in poses]),
        tumor_hits=[h for r in poses for h in r.tumor_hits],
        readings=readings,
        looks_per_pose=np.array([len(r.observed) for r in poses], dtype=np.int64),
    )


def _union(a: NDArray[np.int64], b: NDArray[np.int64], n: int) -> NDArray[np.int64]:
    """``np.union1d(a, b)`` of ids in ``0 … n − 1`` by a mask (no sort)."""
    mask = np.zeros(n, dtype=bool)
    mask[a] = True
    mask[b] = True
    return np.flatnonzero(mask)


def start_vertex_for(scenario: Scenario, seed: int) -> int:
    """The start vertex drawn uniformly from the workspace with ``seed``."""
    rng = np.random.default_rng([int(seed), 0x57A27])
    return int(rng.integers(scenario.workspace.n_vertices))


class Episode:
    """One running episode: the map, the planner and the sensed record, stepped by
    :meth:`step` (the public stepping API; :func:`run_episode` and the figure snapshot
    both drive it, so there is one loop).

    Typical use::

        ep = Episode(world, config, make_planner("ours", config), start)
        ep.sense_start()
        while not ep.done:
            record = ep.step()
        result = ep.result(method="ours", seed=0)

    An iteration is :meth:`plan` (update the map, measure, ask the planner: the next
    :class:`Segment`, cut where execution stops) and then either :meth:`advance` (sense
    along it in simulation, against the world's truth; :meth:`step` is the two) or
    :meth:`observe` (what a robot reported at the poses it visited, and where it is if
    it left the plan): the planning sessions of the service drive the episode this way,
    so a robot that follows the plan gets the batch episode's path and lengths.

    Finer steps (as :func:`~anatomap.planner.episode.snapshot.planning_snapshot` uses
    them): :meth:`update_map` then :meth:`evaluate_ei` (the map's view now),
    :meth:`context` (what a planner sees), :meth:`execute` (move and sense).
    """

    #: The segment planned and not yet executed, with its iteration's record so far.
    _planned: tuple[Segment, IterationRecord] | None = None
    #: The map stop rule's residual fraction at the last plan (NaN before).
    last_residual_fraction: float = float("nan")

    def __init__(self, world: World, config: EpisodeConfig, planner: Planner, start: int) -> None:
        n = world.graph.n
        if not 0 <= int(start) < n:
            raise ConfigError(f"start_vertex {start} is not a workspace vertex (0..{n - 1})")
        start = int(start)
        self.world = world
        self.config = config
        self.planner = planner
        self.start = start
        self.map = world.new_map(map_config_for(planner, config.map))
        #: The map's occupancy before any data at the lattice (None: ½ everywhere, a
        #: zero-mean weight prior); planners read it as PlanContext.map_prior.
        self.map_prior: NDArray[np.float64] | None = None
        if self.map.config.prior_mean != 0.0:
            self.map_prior = self.map.predict(world.phi, world.phi_sq)[0]
        self.observed = np.zeros(len(world.query_points_mm), dtype=bool)
        self._first_scratch = np.full(len(world.query_points_mm), -1, dtype=np.int64)
        #: Per lattice point: the sum of its looks' soft labels and their count, and
        #: whether they say tumor on average (:class:`PlanContext` ``positive``).
        self.reading_sum = np.zeros(len(world.query_points_mm))
        self.look_count = np.zeros(len(world.query_points_mm), dtype=np.int64)
        self.positive = np.zeros(len(world.query_points_mm), dtype=bool)
        #: Observations not yet in the map: (lattice ids, soft labels, weights) batches.
        self.pending: list[tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]] = []
        self.detected = np.zeros(len(world.tumor_points_mm), dtype=bool)
        self.current = start
        self.length_mm = 0.0
        self.path = [start]
        self.positions = [world.positions_mm[start].copy()]
        self.curve: list[list[float]] = []
        self.crossed_at: float | None = None
        self.g = np.zeros(world.graph.n)
        self._changed_points: NDArray[np.int64] | None = None
        self.ei = np.zeros(len(world.query_points_mm))
        self.occ = (
            np.full(len(world.query_points_mm), 0.5)
            if self.map_prior is None
            else self.map_prior.copy()
        )
        self.std = np.zeros(len(world.query_points_mm))
        self.hideable: NDArray[np.bool_] | None = None
        # Incremental evaluation: hinges whose weights changed since the map was last
        # read (None: all of them), the incumbent of the last EI, and the map-stop
        # measures' running state (unobserved weights, their cone sums).
        self._stale: NDArray[np.int64] | None = None
        self._best_f = float("nan")
        self._stop_w: NDArray[np.float64] | None = None
        self._stop_gain: NDArray[np.float64] | None = None
        self._stop_observed = np.zeros(len(world.query_points_mm), dtype=bool)
        self._stop_iter = 0
        self.records: list[IterationRecord] = []
        self.iteration = 0
        #: Why the episode ended ("" while it runs): target, map, stuck, length_budget,
        #: iteration_budget.
        self.stop_reason = ""
        self.timings = {
            k: 0.0
            for k in (
                "map_update_ms",
                "ei_ms",
                "vertex_values_ms",
                "stop_ms",
                "search_ms",
                "sensing_ms",
            )
        }
        self._t_start = time.perf_counter()
        # Prior values of the map-stop measures (every lattice point unobserved at μ = ½).
        self._stop_ref = prior_stop_measures(world.incidence, config.map.lattice_mm**3)
        #: Noiseless per-point evidence: an observed point's label is known, so sensing it
        #: again teaches nothing and its EI is 0 (see :meth:`look_weights`).
        self.observed_is_known = config.map.evidence == "per-point" and not config.sensor.noisy
        self._ei_observed = np.zeros(len(world.query_points_mm), dtype=bool)
        #: The sensor's RNG (noisy readings; :func:`open_episode` seeds it per trial).
        self.sensor_rng: np.random.Generator = np.random.default_rng([0, _SENSOR_STREAM])
        #: The CT prior fitted into the map (None: no prior; see :meth:`apply_prior`).
        self.prior: CtPrior | None = None
        self.lesion_register: LesionRegister | None = None
        #: The last looks absorbed, with their soft labels (for the logs).
        self.last_looks = np.zeros(0, dtype=np.int64)
        self.last_readings = np.zeros(0, dtype=np.float64)
        self._looks_since_update: list[tuple[NDArray[np.int64], NDArray[np.float64]]] = []
        # Per lesion (the scenario's tumors): arc length at which the map first found it.
        self._lesion_found_at: list[float | None] = [None] * len(world.lesion_slices)
        self.offer_truth(planner)

    def apply_prior(self, prior: CtPrior) -> None:
        """Fit the map to a CT prior before the first look: the prior's soft labels on
        the lattice points it covers enter as pseudo-observations of weight
        ``prior.confidence`` (see :mod:`anatomap.planner.sensing.prior`). A label is the
        CT's odds against the base rate, so over a map whose own prior is π (not ½:
        :attr:`map_prior`) it becomes ``σ(logit y + logit π)``: a CT at the base rate
        says what the map already assumes."""
        rows = prior.rows
        if len(rows):
            weights = np.full(len(rows), self.config.prior.confidence)
            labels = prior.soft_labels[rows]
            if self.map_prior is not None:  # the CT's odds on top of the map's prior odds
                pi = np.clip(self.map_prior[rows], 1e-12, 1 - 1e-12)
                y = np.clip(labels, 1e-12, 1 - 1e-12)
                labels = 1.0 / (1.0 + (1.0 - y) * (1.0 - pi) / (y * pi))
            self.map.update(self.world.phi[rows], labels, weights=weights)
        self.prior = prior
        self._stale = None
        cfg = self.config.prior
        if cfg.lesion_register:
            self.lesion_register = LesionRegister.from_lesions(
                self.world.query_points_mm,
                self.world.lattice.spacing_mm,
                prior.lesion_centres_mm,
                prior.lesion_radii_mm,
                cfg.registration_sigma_mm,
                cfg.lesion_existence,
                tree=self.world.query_tree,
            )

    def sense_start(self) -> None:
        """The first observation, at the start pose (Algorithm 1, line 7)."""
        w = self.world
        t0 = time.perf_counter()
        self.sense(w.positions_mm[self.start][None], w.normals[self.start][None], np.zeros(1))
        self.timings["sensing_ms"] += (time.perf_counter() - t0) * 1e3
        if self.crossed_at is not None:
            self.stop_reason = "target"

    def offer_truth(self, planner: Planner) -> None:
        """Hand this episode's :meth:`ground_truth` to a planner that declares
        ``uses_truth`` (the oracle); every other planner gets nothing."""
        if isinstance(planner, TruthPlanner) and planner.uses_truth:
            planner.bind_truth(self.ground_truth())

    def ground_truth(self) -> GroundTruth:
        """The truth channel for a planner that declares ``uses_truth`` (the oracle)."""
        detected = self.detected.view()
        detected.flags.writeable = False
        w = self.world
        return GroundTruth(w.tumor_incidence, w.tumor_reachable, detected)

    @property
    def done(self) -> bool:
        return bool(self.stop_reason)

    def context(self) -> PlanContext:
        """What a planner sees now: the map's values and the probe's record, no truth."""
        return PlanContext(
            geometry=self.world.geometry,
            config=self.config,
            g=self.g,
            occupancy=self.occ,
            observed=self.observed,
            ei=self.ei,
            hideable=self.hideable,
            positive=self.positive,
            ct_lesion_value=self._register_value(),
            map_prior=self.map_prior,
        )

    def _register_value(self) -> NDArray[np.float64] | None:
        """The CT lesion register brought up to the probe's record (None without one)."""
        reg = self.lesion_register
        if reg is None:
            return None
        reg.update(self.observed, self.positive)
        ref = self.config.prior.lesion_reference_diameter_mm
        return reg.probability(None if ref is None else 0.5 * ref)

    @property
    def detection(self) -> float:
        n = self.world.n_reachable
        return 1.0 if n == 0 else float(self.detected.sum()) / n

    def target_met(self) -> bool:
        return self.detection >= self.config.stop.detection_target - 1e-12

    def sense(self, apexes: NDArray, axes: NDArray, arcs: NDArray) -> bool:
        """Sense at poses (with cumulative arc length each); True if the target was met."""
        undetected = np.flatnonzero(self.world.tumor_reachable & ~self.detected)
        return self.absorb(self.world.sense(apexes, axes, undetected), arcs)

    def absorb(self, res: SensingResult, arcs: NDArray) -> bool:
        """Record what the poses of ``res`` sensed (their cumulative arc lengths
        ``arcs``): the looks at lattice points with their readings, and the detections,
        pose by pose; True if the detection target was met (the oracle stop).

        Readings: ``res.readings`` when given (a robot's report: labels or tumor
        probabilities per look), else drawn now by :meth:`World.read` from the episode's
        sensor RNG (the noiseless sensor reads the truth). What enters the map is set by
        ``map.evidence`` (see :meth:`look_weights`); detection stays truth-side. ``arcs``
        continue from :attr:`length_mm` (the length before these poses): a look weighs
        the travel from the previous pose under per-mm evidence.
        """
        seen = np.asarray(res.observed, dtype=np.int64)
        if res.readings is not None:  # reported: check them
            readings = np.asarray(res.readings, dtype=np.float64)
            if readings.shape != seen.shape:
                raise ValueError(f"readings: {readings.size} values for {len(seen)} looks")
            if len(readings) and not bool(np.all((readings >= 0.0) & (readings <= 1.0))):
                raise ValueError("readings: tumor probabilities must lie in [0, 1]")
        else:  # drawn by the world's sensor: one per look, in [0, 1] by construction
            readings = self.world.read(res, self.sensor_rng, self.config.sensor)
        self.last_looks, self.last_readings = seen, readings
        self._looks_since_update.append((seen, readings))
        travel = self._look_travel(res, arcs) if self._evidence_mode() == "per-mm" else None
        ids, labels, weights = self.look_weights(seen, readings, travel)
        self.observed[seen] = True
        self._record_readings(seen, readings)
        self.pending.append((ids, labels, weights))
        for arc, hits in zip(arcs, res.tumor_hits, strict=True):
            if len(hits):
                self.detected[hits] = True
                self.curve.append([float(arc), self.detection])
            if self.crossed_at is None and self.target_met():
                self.crossed_at = float(arc)
                if self.config.stop.rule == "oracle":
                    return True
        return False

    def _record_readings(self, seen: NDArray[np.int64], readings: NDArray[np.float64]) -> None:
        """Add looks to the per-point reading record behind :attr:`positive` (a point
        whose looks' mean soft label exceeds ½ reads tumor)."""
        if not len(seen):
            return
        np.add.at(self.reading_sum, seen, readings)
        np.add.at(self.look_count, seen, 1)
        self.positive[seen] = self.reading_sum[seen] > 0.5 * self.look_count[seen]

    def _look_travel(self, res: SensingResult, arcs: NDArray) -> NDArray[np.float64]:
        """The travel (mm) each look stands for: the arc length from the previous pose to
        its pose (one ``planner.step_mm`` for a pose that did not move, e.g. the start,
        or when the looks' poses are not known)."""
        step = self.config.planner.step_mm
        n = len(res.observed)
        arcs = np.asarray(arcs, dtype=np.float64)
        if res.looks_per_pose is None or len(res.looks_per_pose) != len(arcs):
            return np.full(n, step)
        gaps = np.diff(arcs, prepend=self.length_mm)
        gaps = np.where(gaps > 1e-9, gaps, step)
        return np.repeat(gaps, res.looks_per_pose)

    def _evidence_mode(self) -> str:
        """``map.evidence`` as it applies: per-point with a noisy sensor is per-mm."""
        mode = self.config.map.evidence
        return "per-mm" if mode == "per-point" and self.config.sensor.noisy else mode

    def look_weights(
        self,
        seen: NDArray[np.int64],
        readings: NDArray[np.float64],
        travel_mm: NDArray[np.float64] | None = None,
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
        """The observations a batch of looks feeds the map: (lattice ids, soft labels,
        weights), by ``map.evidence``:

        - ``per-look``: every look weight 1 (``repeat_observations = false``: only a
          point's first look ever, weight 1) — the paper; evidence ∝ 1 / step;
        - ``per-mm``: every look weight (travel it stands for) / ``reference_step_mm``
          (``travel_mm``: the arc from the previous pose, ≈ ``step_mm``), so a pass over a
          point contributes (its chord through the cone) / reference_step_mm whatever the
          step;
        - ``per-point``: noiseless sensor: a point's first look ever, weight
          ``evidence_weight`` (re-seeing adds nothing; the step does not matter); noisy
          sensor: as ``per-mm`` (a single noisy look is not a point's truth).

        Each weight is then multiplied by ``1 + (map.positive_weight − 1) · label``, the
        class weight of tumor evidence (1 by default: unweighted).
        """
        m = self.config.map
        mode = self._evidence_mode()
        first_only = (mode == "per-point") or (mode == "per-look" and not m.repeat_observations)
        if first_only:
            ids, labels = first_looks(seen, readings, self.observed, self._first_scratch)
            w = m.evidence_weight if mode == "per-point" else 1.0
            weights = np.full(len(ids), w)
        elif mode == "per-look":
            ids, labels, weights = seen, readings, np.ones(len(seen))
        else:
            if travel_mm is None:
                travel_mm = np.full(len(seen), self.config.planner.step_mm)
            ids, labels = seen, readings
            weights = np.asarray(travel_mm, dtype=np.float64) / m.reference_step_mm
        if m.positive_weight != 1.0:  # class weight of tumor evidence (map.positive_weight)
            weights = weights * (1.0 + (m.positive_weight - 1.0) * labels)
        return ids, labels, weights

    def update_map(self) -> int:
        """Feed the map what was sensed since the last update; returns the look count.

        A lattice point with several pending observations enters once, with their summed
        weight and their weighted mean soft label (exactly the update of the copies: the
        variational bound is linear in the weighted labels).
        """
        pending = self.pending
        self.pending = []
        self._looks_since_update = []
        seen = np.concatenate([p[0] for p in pending]) if pending else np.zeros(0, np.int64)
        if not len(seen):
            return 0
        labels = self.posterior_labels(seen, np.concatenate([p[1] for p in pending]))
        weights = np.concatenate([p[2] for p in pending])
        ids, inverse = np.unique(seen, return_inverse=True)
        wsum = np.bincount(inverse, weights=weights, minlength=len(ids)).astype(np.float64)
        ysum = np.bincount(inverse, weights=weights * labels, minlength=len(ids))
        self.map.update(self.world.phi[ids], ysum / wsum, weights=wsum)
        changed = self.map.last_block
        if changed is None or self._stale is None or not np.isfinite(self._best_f):
            self._stale = None
        else:
            self._stale = _union(self._stale, changed, self.map.n_hinges)
        self._track_lesions()
        return len(seen)

    def posterior_labels(
        self, ids: NDArray[np.int64], readings: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """The soft labels the map learns from looks at ``ids`` with readings ``r`` =
        P(tumor | reading) at 1:1 odds: the E-step of EM for a logistic map under a
        noisy sensor, q = p r / (p r + (1 − p)(1 − r)) with p the map's occupancy at the
        point before this update (posterior odds = map odds × reading odds). Readings of
        0 or 1 (the noiseless sensor) stay as they are. Repeated healthy readings at
        depth thus drive the map towards 0 instead of averaging at the weak label of one
        look."""
        soft = (readings > 0.0) & (readings < 1.0)
        if not np.any(soft):
            return readings
        w = self.world
        p, _ = self.map.predict_rows(w.phi, w.phi_sq, ids[soft])
        r = readings[soft]
        out = readings.copy()
        out[soft] = p * r / (p * r + (1.0 - p) * (1.0 - r))
        return out

    def _track_lesions(self) -> None:
        """Record the arc length at which each lesion is first found by the map
        (occupancy > 0.5 on at least half its points; evaluation only)."""
        todo = [k for k, a in enumerate(self._lesion_found_at) if a is None]
        if not todo:
            return
        for k in todo:
            if self.world.lesion_found(self.map, k):
                self._lesion_found_at[k] = float(self.length_mm)

    @property
    def ei_known(self) -> NDArray[np.bool_]:
        """The lattice points whose EI the last :meth:`evaluate_ei` set to 0 as known
        (observed then, under :attr:`observed_is_known`; none otherwise). Read-only."""
        out = self._ei_observed if self.observed_is_known else np.zeros_like(self.observed)
        view = out.view()
        view.flags.writeable = False
        return view

    def evaluate_ei(self) -> tuple[float, float]:
        """The map's view now: occupancy, EI on the lattice, vertex values ``g``.

        Incremental and exact: after a local map update only the query points whose
        features reach a changed hinge are predicted again, EI is recomputed there (or
        everywhere when the incumbent max changed), and ``g`` only for the vertices
        whose cone holds a point whose EI changed. The arrays are new each time (a
        planner may keep the previous ones). Under noiseless per-point evidence an
        observed point's EI is 0 (its label is known: :attr:`observed_is_known`).
        Returns (predict + EI ms, ``g`` ms).
        """
        t0 = time.perf_counter()
        w, xi = self.world, self.config.planner.xi
        stale = self._stale
        if stale is None:
            p, std = self.map.predict(w.phi, w.phi_sq)
            rows: NDArray[np.int64] | None = None
        else:
            rows = w.points_touching(stale)
            p, std = self.occ.copy(), self.std.copy()
            p[rows], std[rows] = self.map.predict_rows(w.phi, w.phi_sq, rows)
        self._changed_points = rows  # where the occupancy changed (None: anywhere)
        # What EI scores: the occupancy, or (planner.ei_occupancy = against-prior) its odds
        # against the map's own prior, ½ where nothing is known.
        q = p
        if self.map_prior is not None and self.config.planner.ei_occupancy == "against-prior":
            q = calibrate(p, 0.5, self.map_prior)
        best = float(q.max())
        known = self.observed_is_known
        if rows is None or best != self._best_f:
            ei = expected_improvement(q, std, best, xi)
            rows = None
            if known:
                ei[self.observed] = 0.0
        else:
            if known:  # newly observed points lose their EI even if the map missed them
                newly = np.flatnonzero(self.observed & ~self._ei_observed)
                rows = _union(rows, newly, len(self.observed))
            ei = self.ei.copy()
            ei[rows] = expected_improvement(q[rows], std[rows], best, xi)
            if known:
                ei[rows[self.observed[rows]]] = 0.0
        self._ei_observed = self.observed.copy()
        self.occ, self.std, self.ei, self._best_f = p, std, ei, best
        self._stale = np.zeros(0, dtype=np.int64)
        t1 = time.perf_counter()
        if rows is None:
            self.g = vertex_values(w.incidence_cells, ei)
        else:
            verts = w.vertices_seeing(rows)
            g = self.g.copy()
            g[verts] = vertex_values(w.incidence_cells, ei, verts)
            self.g = g
        t2 = time.perf_counter()
        return (t1 - t0) * 1e3, (t2 - t1) * 1e3

    def stop_measures(self) -> tuple[float, float]:
        """:func:`~anatomap.planner.stopping.map_stop_measures` of the map now, kept up
        to date incrementally: only the lattice points whose occupancy changed or that
        were observed since the last call change the cone sums (re-summed in full
        every 32 calls so rounding cannot drift)."""
        w = self.world
        vq = self.config.map.lattice_mm**3
        rows = self._changed_points
        self._stop_iter += 1
        # The map's odds against its own prior (½ under the zero-mean prior), so the
        # measures start at their prior values whatever the map's prior.
        new_w = unobserved_weights(self.occ, self.observed, vq, prior=self.map_prior)
        if (
            self._stop_w is None
            or self._stop_gain is None
            or rows is None
            or (self._stop_iter % 32 == 0)
        ):
            gain = np.asarray(w.incidence @ new_w).ravel()
        else:
            newly = np.flatnonzero(self.observed & ~self._stop_observed)
            changed = _union(rows, newly, len(self.observed))
            delta = new_w[changed] - self._stop_w[changed]
            nz = delta != 0
            csc = w.incidence_csc  # A[:, cols] @ x without slicing A (scipy's sums)
            cols = changed[nz]
            gain = self._stop_gain + csc_columns_matvec(
                csc.indptr, csc.indices, csc.data, cols, delta[nz], csc.shape[0]
            )
        self._stop_w, self._stop_gain = new_w, gain
        self._stop_observed = self.observed.copy()
        return float(new_w.sum()), float(gain.max()) if len(gain) else 0.0

    # ------------------------------------------------------------------ stepping
    #
    # One iteration is plan() → (the probe moves and senses) → advance()/observe().
    # run_episode and step() sense in simulation (world.sense_edge against the truth);
    # a planning session gets the same Segment, lets a robot (or a client-side
    # simulator) sense along it, and reports what was sensed through observe(). Both
    # go through _traverse(), so there is one loop.

    def segment_for(self, path: list[int], budget_mm: float) -> list[int]:
        """The prefix of ``path`` that execution would cover: up to the first vertex at
        which ``budget_mm`` have been travelled or the episode's length budget is spent
        (the same arithmetic as the traversal, so the two agree exactly)."""
        w = self.world
        travelled, length = 0.0, self.length_mm
        out = [path[0]]
        for u, v in itertools.pairwise(path):
            seg = float(np.linalg.norm(w.positions_mm[v] - w.positions_mm[u]))
            length += seg
            travelled += seg
            out.append(v)
            if travelled >= budget_mm - 1e-9 or length >= self.config.stop.max_length_mm:
                break
        return out

    def plan(self) -> Segment | None:
        """The first half of an iteration: update the map with what was sensed since
        the last one, evaluate EI and the stop measures, and ask the planner for the
        next path, cut where execution would stop (the replanning budget, the length
        budget). Returns the :class:`Segment` to execute, or None when the map stop
        rule ended the episode (:attr:`stop_reason` is then ``"map"``). Complete the
        iteration with :meth:`advance` (simulated sensing) or :meth:`observe`."""
        if self.done:
            raise RuntimeError(f"the episode is over ({self.stop_reason})")
        if self._planned is not None:
            raise RuntimeError("a segment is planned and not yet executed")
        world, config, stop = self.world, self.config, self.config.stop
        self.iteration += 1
        t0 = time.perf_counter()
        n_new = self.update_map()
        t_map = (time.perf_counter() - t0) * 1e3
        t_ei, t_vv = self.evaluate_ei()
        t0 = time.perf_counter()
        residual, best_cone = self.stop_measures()
        self.hideable = hideable_points(world.geometry, self.observed, stop.min_tumor_radius_mm)
        hide = float(self.hideable.sum())
        hide_frac = hide / max(1, len(self.observed))
        t_stop = (time.perf_counter() - t0) * 1e3
        ref = self._stop_ref
        self.last_residual_fraction = residual / ref[0] if ref[0] else 0.0
        if stop.rule == "map" and stop.map_says_done(
            residual / ref[0], best_cone / ref[1], hide_frac
        ):
            self.stop_reason = "map"
            return None
        t0 = time.perf_counter()
        path, goal = self.planner.next_path(self.context(), self.current)
        t_search = (time.perf_counter() - t0) * 1e3
        replan_mm = self.planner.replan_mm
        budget = float("inf") if replan_mm is None else float(replan_mm)
        vertices = [self.current] if len(path) < 2 else self.segment_for(list(path), budget)
        rec = IterationRecord(
            iteration=self.iteration,
            arc_length_mm=self.length_mm,
            detection_fraction=self.detection,
            max_ei=float(self.g.max()) if len(self.g) else 0.0,
            goal_vertex=goal,
            segment=[],
            map_update_ms=t_map,
            ei_ms=t_ei,
            vertex_values_ms=t_vv,
            search_ms=t_search,
            sensing_ms=0.0,
            new_points=n_new,
            stop_ms=t_stop,
            residual_mm3=residual,
            best_cone_mm3=best_cone,
            hideable_mm3=hide * config.map.lattice_mm**3,
        )
        seg = Segment(
            iteration=self.iteration,
            goal=int(goal),
            vertices=[int(v) for v in vertices],
            steps=self._steps(vertices),
            stuck=len(path) < 2,
        )
        self._planned = (seg, rec)
        return seg

    @property
    def planned(self) -> Segment | None:
        """The segment planned and not yet executed (None between iterations)."""
        return None if self._planned is None else self._planned[0]

    def _steps(self, vertices: list[int]) -> list[int]:
        """Sensing poses per edge: every ``step_mm`` along it, at ``t = 1/n … 1``."""
        w, step = self.world, self.config.planner.step_mm
        out = []
        for u, v in itertools.pairwise(vertices):
            seg = float(np.linalg.norm(w.positions_mm[v] - w.positions_mm[u]))
            out.append(max(1, int(np.ceil(seg / step - 1e-9))))
        return out

    def _traverse(
        self, u: int, v: int, n: int, res: SensingResult, apexes: NDArray, reached: list[int]
    ) -> bool:
        """Travel edge ``u → v`` whose ``n`` poses sensed ``res`` (apexes ``apexes``);
        stop inside it when the target is met (the oracle stop). True when met."""
        w = self.world
        a, b = w.positions_mm[u], w.positions_mm[v]
        seg = float(np.linalg.norm(b - a))
        t = np.arange(1, n + 1) / n
        arcs = self.length_mm + t * seg
        met = self.absorb(res, arcs)
        if met:
            k = int(np.searchsorted(arcs, self.crossed_at or arcs[-1]))
            frac = t[min(k, n - 1)]
            self.length_mm += frac * seg
            self.positions.append(apexes[min(k, n - 1)].copy())
            if frac >= 1.0 - 1e-12:
                reached.append(v)
                self.path.append(v)
                self.current = v
            return True
        self.length_mm += seg
        reached.append(v)
        self.path.append(v)
        self.positions.append(b.copy())
        self.current = v
        return False

    def _finish(self, reached: list[int], met: bool, sensing_ms: float) -> IterationRecord:
        """Close the planned iteration: its record, the timings, the stop reason."""
        assert self._planned is not None
        seg, rec = self._planned
        self._planned = None
        if seg.stuck:
            self.stop_reason = "stuck"
        rec.arc_length_mm = self.length_mm
        rec.detection_fraction = self.detection
        rec.segment = reached
        rec.sensing_ms = sensing_ms
        self.records.append(rec)
        for key in self.timings:
            self.timings[key] += getattr(rec, key)
        stop = self.config.stop
        if met:
            self.stop_reason = "target"
        elif self.length_mm >= stop.max_length_mm:
            self.stop_reason = "length_budget"
        elif self.iteration >= stop.max_iterations:
            self.stop_reason = "iteration_budget"
        return rec

    def advance(self) -> IterationRecord:
        """Execute the planned segment in simulation: sense along every edge against
        the world's truth (:meth:`World.sense_edge`), then close the iteration."""
        if self._planned is None:
            raise RuntimeError("no segment is planned: call plan() first")
        seg = self._planned[0]
        t0 = time.perf_counter()
        reached, met = [seg.vertices[0]], False
        for (u, v), n in zip(itertools.pairwise(seg.vertices), seg.steps, strict=True):
            res, apexes = self.world.sense_edge(
                u, v, n, self.detected, geometry=self.config.sensor.noisy
            )
            if self._traverse(u, v, n, res, apexes, reached):
                met = True
                break
        return self._finish(reached, met, (time.perf_counter() - t0) * 1e3)

    def observe(
        self,
        readings: list[SensingResult],
        *,
        deviation: Deviation | None = None,
    ) -> IterationRecord:
        """Close the planned iteration with what the probe reported: ``readings`` are
        the planned sensing poses it visited, in order from the first (a prefix of
        :meth:`Segment.poses`; each a one-pose :class:`SensingResult`: the lattice ids
        it observed and the tumor points it detected). When every pose of an edge is
        reported the edge is travelled exactly as in simulation (so a robot that follows
        the plan gives the batch episode's path and lengths). ``deviation``: where the
        probe is now, when it left the plan (the readings must then end on a vertex or
        at the deviation); its own reading is absorbed there."""
        if self._planned is None:
            raise RuntimeError("no segment is planned: call plan() first")
        seg = self._planned[0]
        t0 = time.perf_counter()
        reached, met, k = [seg.vertices[0]], False, 0
        edges = list(zip(itertools.pairwise(seg.vertices), seg.steps, strict=True))
        for (u, v), n in edges:
            if k >= len(readings):
                break
            got = readings[k : k + n]
            k += len(got)
            # The edge's pose apexes (without the simulated sensor's cone lookups,
            # which a reported edge does not need).
            apexes, _ = self.world.edge_pose_geometry(u, v, n)
            a, b = self.world.positions_mm[u], self.world.positions_mm[v]
            if len(got) == n:
                res = _poses_result(got)
                if self._traverse(u, v, n, res, apexes, reached):
                    met = True
                    break
                continue
            # The probe stopped inside this edge: the poses it reached count, at their
            # arc lengths; it is then wherever the deviation says.
            edge_len = float(np.linalg.norm(b - a))
            t = np.arange(1, len(got) + 1) / n
            res = _poses_result(got)
            met = self.absorb(res, self.length_mm + t * edge_len)
            if met:
                j = int(np.searchsorted(self.length_mm + t * edge_len, self.crossed_at or 0.0))
                self.length_mm += t[min(j, len(got) - 1)] * edge_len
                self.positions.append(apexes[min(j, len(got) - 1)].copy())
            else:
                self.length_mm += t[-1] * edge_len
                self.positions.append(apexes[len(got) - 1].copy())
            break
        if not met and deviation is not None:
            pos = np.asarray(deviation.position_mm, dtype=np.float64)
            self.length_mm += float(np.linalg.norm(pos - self.positions[-1]))
            self.positions.append(pos.copy())
            if deviation.vertex != self.current:
                reached.append(int(deviation.vertex))
                self.path.append(int(deviation.vertex))
            self.current = int(deviation.vertex)
            if deviation.reading is not None:
                met = self.absorb(deviation.reading, np.array([self.length_mm]))
        return self._finish(reached, met, (time.perf_counter() - t0) * 1e3)

    def execute(self, path: list[int], budget_mm: float) -> tuple[list[int], bool]:
        """Move along ``path`` sensing every step (in simulation); stop after
        ``budget_mm`` (at a vertex), at the path's end, or when the target is met.
        Returns (vertices reached, met). The finer step the figure snapshot uses; the
        loop itself goes through :meth:`plan` and :meth:`advance`."""
        vertices = self.segment_for(path, budget_mm)
        reached, met = [vertices[0]], False
        for (u, v), n in zip(itertools.pairwise(vertices), self._steps(vertices), strict=True):
            res, apexes = self.world.sense_edge(
                u, v, n, self.detected, geometry=self.config.sensor.noisy
            )
            if self._traverse(u, v, n, res, apexes, reached):
                met = True
                break
        return reached, met

    def step(self) -> IterationRecord | None:
        """One planning iteration in simulation: :meth:`plan`, then :meth:`advance`.

        Returns the iteration's record, or None when the map stop rule ended the episode
        before planning. Sets :attr:`stop_reason` when the episode is over.
        """
        if self.plan() is None:
            return None
        return self.advance()

    def view(self, record: IterationRecord) -> IterationView:
        """What ``on_iteration`` callbacks see (the arrays are the episode's own)."""
        world = self.world
        return IterationView(
            record=record,
            query_points_mm=world.query_points_mm,
            occupancy=self.occ,
            ei=self.ei,
            probe_position_mm=self.positions[-1],
            probe_normal=world.normals[self.current],
            path_positions_mm=np.asarray(self.positions),
            ct_lesion_probability=(
                None if self.lesion_register is None else self.lesion_register.probability()
            ),
            **self._recent_readings(),
        )

    def _recent_readings(self) -> dict[str, NDArray[np.float64]]:
        """The looks since the last map update, averaged per lattice point."""
        looks = self._looks_since_update
        if not looks:
            return {}
        ids = np.concatenate([x[0] for x in looks])
        vals = np.concatenate([x[1] for x in looks])
        uniq, inverse = np.unique(ids, return_inverse=True)
        mean = np.bincount(inverse, weights=vals) / np.bincount(inverse)
        return {"readings_points_mm": self.world.query_points_mm[uniq], "readings": mean}

    def result(self, *, method: str, seed: int) -> EpisodeResult:
        """Absorb what was sensed since the last update, score the final map, and report."""
        world, stop = self.world, self.config.stop
        scenario = world.scenario
        t0 = time.perf_counter()
        self.update_map()
        self.timings["map_update_ms"] += (time.perf_counter() - t0) * 1e3
        occ_eval, _ = self.map.predict(world.eval_phi)
        labels = scenario.anatomy.eval_labels
        score = auprc(labels, occ_eval)
        timings = dict(self.timings)
        timings["total_ms"] = (time.perf_counter() - self._t_start) * 1e3
        reason = self.stop_reason
        # Under the map rule "reached" means the target was crossed before the map stopped.
        reached = reason == "target" or (stop.rule == "map" and self.crossed_at is not None)
        n_tumor = len(world.tumor_points_mm)
        curve = self.curve
        lesions = self.lesion_records()
        return EpisodeResult(
            scenario_id=scenario.id,
            method=method,
            start_vertex=self.start,
            seed=int(seed),
            reached=reached,
            stop_reason=reason,
            arc_length_mm=float(self.crossed_at if self.crossed_at is not None else self.length_mm),
            total_length_mm=float(self.length_mm),
            iterations=self.iteration,
            detection_fraction=self.detection,
            reachable_fraction=(world.n_reachable / n_tumor) if n_tumor else 1.0,
            auprc=score,
            positive_rate=float(labels.mean()) if len(labels) else 0.0,
            path=[int(v) for v in self.path],
            path_positions_mm=[[float(x) for x in p] for p in self.positions],
            detection_curve=[[0.0, 0.0], *curve] if curve and curve[0][0] > 0 else curve,
            timings=timings,
            records=self.records,
            config=self.config.to_dict(),
            eval_occupancy=occ_eval,
            stop_rule=stop.rule,
            crossed_target=self.crossed_at is not None,
            lesions=lesions,
        )

    def lesion_records(self) -> list[dict[str, Any]]:
        """The per-lesion metrics of the map now (see :attr:`EpisodeResult.lesions`)."""
        w = self.world
        if not w.lesion_slices:
            return []
        occ_q, _ = self.map.predict(w.phi, w.phi_sq)
        out = []
        for k, sl in enumerate(w.lesion_slices):
            occ = w.lesion_occupancy(self.map, k)
            frac = float(np.mean(occ > 0.5))
            found = frac >= 0.5
            out.append(
                {
                    "index": k,
                    "diameter_mm": float(w.lesion_diameters_mm[k]),
                    "n_points": int(sl.stop - sl.start),
                    "found": bool(found),
                    "found_arc_mm": self._lesion_found_at[k] if found else None,
                    "localisation_error_mm": w.lesion_localisation_error_mm(occ_q, k),
                    "occupied_fraction": frac,
                    "reachable_fraction": float(np.mean(w.tumor_reachable[sl])),
                    "prior_shown": None if self.prior is None else bool(self.prior.shown[k]),
                }
            )
        return out


def open_episode(
    world: World, method: str | Planner, config: EpisodeConfig, start_vertex: int, seed: int
) -> Episode:
    """A new episode of ``method`` on ``world`` at ``start_vertex``, its first pose sensed.

    The one place an episode is set up: :func:`run_episode` (batch evaluation) and the
    service's planning sessions both call it, so that the same (world, method, config,
    start, seed) gives the same episode whichever drives it. ``seed`` is the trial's seed:
    it seeds the sensor's RNG (noisy readings) and the CT prior (``prior.source = ct``,
    fitted into the map here, before the first look), each on a stream of its own.
    ``method`` is a registered method's name, or a planner built for ``config`` (a
    script's own, e.g. ``benchmarks/lattice_oracle.py``'s).
    """
    planner = make_planner(method, config) if isinstance(method, str) else method
    ep = Episode(world, config, planner, int(start_vertex))
    ep.sensor_rng = np.random.default_rng([int(seed), _SENSOR_STREAM])
    if config.prior.source == "ct":
        ep.apply_prior(ct_prior(world, config.prior, prior_rng(seed)))
    ep.sense_start()
    return ep


def run_episode(
    scenario: Scenario,
    method: str,
    *,
    config: EpisodeConfig | None = None,
    start_vertex: int | None = None,
    seed: int = 0,
    world: World | None = None,
    on_iteration: Callable[[IterationView], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
) -> EpisodeResult:
    """Run one sensing episode of ``method`` on ``scenario``.

    Parameters
    ----------
    scenario : Scenario
    method : str — a registered method (``registry.available_methods()``).
    config : EpisodeConfig — sensor, map, planner, stop and method settings (defaults: paper).
    start_vertex : int — the first pose; drawn from ``seed`` when None.
    seed : int — recorded with the result; draws the start vertex when not given.
    world : World — precomputed sensing geometry (built and cached when None).
    on_iteration : called after every iteration with an :class:`IterationView`.
    should_cancel : polled before every iteration; True raises :class:`EpisodeCancelled`.
    """
    config = config or EpisodeConfig()
    if world is None:
        world = build_world(scenario, config)
    if start_vertex is None:
        start_vertex = start_vertex_for(scenario, seed)
    ep = open_episode(world, method, config, int(start_vertex), seed)
    while not ep.done:
        if should_cancel is not None and should_cancel():
            raise EpisodeCancelled(f"episode of {method} on {scenario.id} cancelled")
        if ep.plan() is None:  # the map stop rule ended it
            break
        rec = ep.advance()  # sense along the segment in simulation
        if on_iteration is not None:
            on_iteration(ep.view(rec))
    return ep.result(method=method, seed=seed)
