"""Planning sessions: an episode stepped by a robot (or a simulator) over REST.

A session is one :class:`~anatomap.planner.episode.Episode`, opened by
:func:`~anatomap.planner.episode.open_episode` exactly as a batch trial is, and stepped
with :meth:`Episode.plan` (→ the next :class:`Segment`) and :meth:`Episode.observe` /
:meth:`Episode.advance` (what was sensed along it). This module is the part that runs
inside the session process (:mod:`anatomap.service.sessionproc`): validation of reported
observations, their snapping onto the query lattice, the durable observation log and the
rebuild of a session by replaying it.

Files, under ``<data_dir>/sessions/<id>/``:

====================  =====================================================================
``session.json``      the creation request, normalised (scenario or inline workspace,
                      method, config, seed, start vertex, start reading); written atomically
``observations.jsonl``  the observation log, the session's source of truth: one line per
                      applied observation (its ``seq``, the body's sha256, the answer's
                      sha256, the normalised readings: lattice ids and labels or
                      probabilities per pose, the deviation vertex), on disk
                      (``fdatasync``) before the answer is sent; a torn last line is cut
``events.jsonl``      SSE events (``state``, ``iteration``), as for jobs, written after
                      the answer (as is the MCAP log: both derive from the observations)
``log.mcap``          the Foxglove log (the job channels), rewritten when a session is
                      rebuilt; ``.size`` sidecar while it is open
====================  =====================================================================

Replaying the log through the same code gives the same episode: BLAS runs on one thread
in the session process (as in batch evaluation), and each answer's hash is kept in the log
and checked on replay.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import io
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from numpy.typing import NDArray
from pydantic import ValidationError

from anatomap.planner.caching import SCENARIO_CACHE_SIZE, BoundedCache
from anatomap.planner.config import EpisodeConfig
from anatomap.planner.episode import (
    Deviation,
    Episode,
    Segment,
    open_episode,
    start_vertex_for,
)
from anatomap.planner.errors import ConfigError, ScenarioError, ScenarioNotFound
from anatomap.planner.evaluation.sweep import trial_record
from anatomap.planner.scenario import (
    LABEL_ORGAN,
    Anatomy,
    LabelVolume,
    Scenario,
    Workspace,
    load_scenario,
    read_manifest,
    scenario_dir,
)
from anatomap.planner.sensing.world import SensingResult, World, build_world
from anatomap.planner.storage import atomic_write_json
from anatomap.service.errors import validation_body
from anatomap.service.eventlog import append_event, repair
from anatomap.service.mcaplog import McapLog
from anatomap.service.sessions_input import (
    Decoded,
    ObservationArrays,
    SnapError,
    Snapper,
    parse_observation,
    reading_arrays,
)
from anatomap.service.sessions_models import Reading

__all__ = ["Answer", "Limits", "LiveSession", "SessionFiles", "create_session", "load_session"]

MM = 1e-3


@dataclass(frozen=True)
class Limits:
    """The session limits of :class:`~anatomap.service.settings.Settings` (plain data)."""

    max_points: int = 200_000
    max_poses: int = 2_000
    snap_tolerance_mm: float = 0.5
    deviation_tolerance_mm: float = 10.0


@dataclass(frozen=True)
class Answer:
    """An HTTP answer built in the session process."""

    status: int
    body: bytes
    media_type: str = "application/json"
    #: Where the session process spent the time on an observation (``parse;dur=…,
    #: check;…, step;…, plan;…, answer;…, log;…`` in ms: parsing and validating the
    #: body; snapping and the checks against the session; absorbing what was sensed
    #: (or simulating it); the planner's next iteration; the answer's JSON and hash;
    #: the log line, on disk), sent as ``X-Session-Timing``.
    timing: str = ""

    @classmethod
    def json(cls, status: int, doc: Any) -> Answer:
        return cls(status, _dumps(doc))


def _dumps(doc: Any) -> bytes:
    return json.dumps(doc, separators=(",", ":"), allow_nan=False, default=_plain).encode()


def _plain(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")


def _error(status: int, field: str, msg: str, kind: str = "value_error") -> Answer:
    loc: list[str | int] = ["body", *[int(p) if p.isdigit() else p for p in field.split(".")]]
    error = "ObservationError" if status == 422 else "SessionConflict"
    return Answer.json(
        status,
        {
            "detail": f"{field}: {msg}",
            "error": error,
            "errors": [{"loc": loc, "field": field, "type": kind, "msg": msg}]
            if status == 422
            else None,
        },
    )


class Rejected(Exception):
    """An observation refused before anything changed (the answer says why)."""

    def __init__(self, answer: Answer) -> None:
        super().__init__(answer.body.decode())
        self.answer = answer


@dataclass(frozen=True)
class SessionFiles:
    dir: Path

    @property
    def spec(self) -> Path:
        return self.dir / "session.json"

    @property
    def observations(self) -> Path:
        return self.dir / "observations.jsonl"

    @property
    def events(self) -> Path:
        return self.dir / "events.jsonl"

    @property
    def mcap(self) -> Path:
        return self.dir / "log.mcap"


# ----------------------------------------------------------------------------- worlds

_SCENARIOS: BoundedCache[tuple[str, str], Scenario] = BoundedCache(SCENARIO_CACHE_SIZE)


def _stored_scenario(store: Path, scenario_id: str) -> Scenario:
    directory = scenario_dir(store, scenario_id)
    try:
        key = (str(directory), str(read_manifest(directory).get("content_sha256")))
    except ScenarioNotFound:
        raise ScenarioNotFound(f"no scenario {scenario_id!r} in the store") from None
    return _SCENARIOS.get_or_create(key, lambda: load_scenario(directory))


def inline_scenario(spec: dict[str, Any], config: EpisodeConfig) -> Scenario:
    """A scenario of an inline workspace and anatomy box, without truth: every point of
    the box is tissue (the query lattice is the box's lattice within sensor reach), no
    tumor is known, and there are no evaluation points."""
    ws = spec["workspace"]
    pos = np.asarray(ws["positions_mm"], dtype=np.float64)
    normals = np.asarray(ws["normals"], dtype=np.float64)
    if normals.shape != pos.shape:
        raise ConfigError(f"workspace.normals: {len(normals)} normals for {len(pos)} positions_mm")
    norms = np.linalg.norm(normals, axis=1)
    if np.any(norms < 1e-9):
        raise ConfigError("workspace.normals: a normal has zero length")
    normals = normals / norms[:, None]
    edges = np.asarray(ws["edges"], dtype=np.int64).reshape(-1, 2)
    n = len(pos)
    if edges.min() < 0 or edges.max() >= n:
        raise ConfigError(f"workspace.edges: vertex index out of range 0..{n - 1}")
    if np.any(edges[:, 0] == edges[:, 1]):
        raise ConfigError("workspace.edges: an edge joins a vertex to itself")
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    lengths = np.linalg.norm(pos[edges[:, 0]] - pos[edges[:, 1]], axis=1)
    grid = ws.get("grid_ij")
    grid_ij = (
        np.asarray(grid, dtype=np.int64)
        if grid is not None
        else np.stack([np.arange(n), np.zeros(n, dtype=np.int64)], axis=1)
    )
    if len(grid_ij) != n:
        raise ConfigError(f"workspace.grid_ij: {len(grid_ij)} rows for {n} positions_mm")
    lo, hi = (np.asarray(b, dtype=np.float64) for b in spec["anatomy_box_mm"])
    if np.any(hi <= lo):
        raise ConfigError("anatomy_box_mm: the second corner must exceed the first on every axis")
    sp = config.map.lattice_mm
    shape = tuple(int(s) for s in np.ceil((hi - lo) / sp).astype(np.int64) + 2)
    if math.prod(shape) > 50_000_000:
        raise ConfigError("anatomy_box_mm: the box is too large for map.lattice_mm")
    affine = np.eye(4)
    affine[:3, :3] *= sp
    affine[:3, 3] = lo - sp / 2
    truth = LabelVolume(np.full(shape, LABEL_ORGAN, dtype=np.uint8), affine)
    try:
        return Scenario(
            id="inline",
            workspace=Workspace(pos, normals, edges, lengths.astype(np.float64), grid_ij),
            tumors=(),
            truth=truth,
            anatomy=Anatomy(lo, hi, np.zeros((0, 3)), np.zeros(0, dtype=bool)),
            meta={"source": "inline session workspace"},
        )
    except ScenarioError as exc:
        raise ConfigError(str(exc)) from None


# ----------------------------------------------------------------------------- session


class LiveSession:
    """One session in memory: its world, its episode and what it answered."""

    def __init__(
        self,
        session_id: str,
        files: SessionFiles,
        spec: dict[str, Any],
        store: Path,
        limits: Limits,
    ) -> None:
        self.id = session_id
        self.files = files
        self.spec = spec
        self.limits = limits
        self.config = EpisodeConfig.from_dict(spec["config"])
        if spec.get("scenario_id") is not None:
            self.scenario = _stored_scenario(store, spec["scenario_id"])
            self.has_truth = True
        else:
            self.scenario = inline_scenario(spec, self.config)
            self.has_truth = False
        truth_world = build_world(self.scenario, self.config)
        self.truth_world = truth_world
        # The session's own view of the world: the shared geometry, caches and truth
        # (simulated steps read it); what the probe reports reaches the map as the
        # readings of its SensingResults, never through the world's labels.
        world = copy.copy(truth_world)
        self.world = world
        self.method = str(spec["method"])
        self.seed = int(spec["seed"])
        self.start = int(spec["start_vertex"])
        self.last_seq: int | None = None
        self.answers: dict[int, tuple[str, bytes]] = {}
        self._ignored = 0
        self._decoded: list[Decoded] = []
        self.created_at = float(spec.get("created_at", time.time()))
        self._result: dict[str, Any] | None = None
        self.log: McapLog | None = None
        #: Log iterations after the answer is sent (live requests), not before it.
        self.defer_log = False
        self._views: list[Any] = []
        #: The observation log, open for appending once the first line is written.
        self._obs_fd: int | None = None
        self.plan_s = 0.0
        #: What a request parsed, freed after its answer is sent (:func:`after_observe`).
        self.spent: list[Any] = []
        start_reading = spec.get("start_reading")
        if start_reading is not None or not self.has_truth:
            ids, values = _decode(start_reading)
            hits = self._truth_hits_at(
                truth_world.positions_mm[self.start], truth_world.normals[self.start]
            )

            def start_sense(apexes: Any, axes: Any, undetected: Any) -> SensingResult:
                return SensingResult(observed=ids, tumor_hits=[hits], readings=values)

            world.sense = start_sense  # type: ignore[method-assign,assignment]
        self.ep: Episode = open_episode(world, self.method, self.config, self.start, self.seed)
        if not self.has_truth:
            # Without truth there is no detection target: only the map rule can stop it.
            self.ep.target_met = lambda: False  # type: ignore[method-assign]
            self.ep.crossed_at, self.ep.stop_reason = None, ""
        self.segment: Segment | None = None
        self._plan()

    # -------------------------------------------------------------- stepping

    def _plan(self) -> None:
        """Plan the next segment (ending the episode when the planner is stuck)."""
        ep = self.ep
        self.segment = None
        while not ep.done:
            seg = ep.plan()
            if seg is None:
                return
            if seg.stuck:
                self._log_iteration(ep.observe([]))
                continue
            self.segment = seg
            return

    def _truth_hits_at(self, apex: NDArray, axis: NDArray) -> NDArray[np.int64]:
        if not self.has_truth:
            return np.zeros(0, dtype=np.int64)
        undetected = np.flatnonzero(self.truth_world.tumor_reachable & ~self.ep_detected())
        res = self.truth_world.sense(apex[None], axis[None], undetected)
        return res.tumor_hits[0]

    def _truth_hits_along(self, seg: Segment, n: int) -> list[NDArray[np.int64]]:
        """The reachable tumor points inside the cone of each of the segment's first
        ``n`` poses (the truth's detections, as the simulated sensor computes them:
        :meth:`World.tumor_hits`)."""
        if not self.has_truth or not n:
            return [np.zeros(0, dtype=np.int64)] * n
        apexes, axes, _ = seg.poses(self.truth_world)
        return self.truth_world.tumor_hits(apexes[:n], axes[:n])

    def ep_detected(self) -> NDArray[np.bool_]:
        ep = getattr(self, "ep", None)
        if ep is None:
            return np.zeros(len(self.truth_world.tumor_points_mm), dtype=bool)
        return ep.detected

    def apply(self, record: dict[str, Any], decoded: list[Decoded] | None = None) -> None:
        """Apply one normalised observation (from a request or from the log).
        ``decoded``: the arrays its readings decode to (poses, then the deviation's),
        when the caller has them (a request: :meth:`normalise`); else from the record."""
        ep, seg = self.ep, self.segment
        assert seg is not None
        if record.get("simulate"):
            rec = ep.advance()
        else:
            readings: list[SensingResult] = []
            detected = ep.detected.copy()
            hits_at = self._truth_hits_along(seg, len(record["poses"]))
            for k, item in enumerate(record["poses"]):
                ids, values = decoded[k] if decoded is not None else _decode(item)
                hits = hits_at[k]
                hits = hits[~detected[hits]]
                detected[hits] = True
                readings.append(SensingResult(observed=ids, tumor_hits=[hits], readings=values))
            deviation = None
            dev = record.get("deviation")
            if dev is not None:
                vertex = int(dev["vertex"])
                position = np.asarray(dev["position_mm"], dtype=np.float64)
                reading = None
                if "ids" in dev:
                    n = len(record["poses"])
                    ids, values = decoded[n] if decoded is not None else _decode(dev)
                    hits = np.zeros(0, dtype=np.int64)
                    if self.has_truth:
                        tw = self.truth_world
                        undetected = np.flatnonzero(tw.tumor_reachable & ~detected)
                        sensed = tw.sense(position[None], tw.normals[vertex][None], undetected)
                        hits = sensed.tumor_hits[0]
                    reading = SensingResult(observed=ids, tumor_hits=[hits], readings=values)
                deviation = Deviation(vertex=vertex, position_mm=position, reading=reading)
            rec = ep.observe(readings, deviation=deviation)
        self._log_iteration(rec)
        t0 = time.perf_counter()
        self._plan()
        #: Time of the last :meth:`apply`'s planning (the planner's next iteration), s.
        self.plan_s = time.perf_counter() - t0

    def _log_iteration(self, rec: Any) -> None:
        if self.log is None:
            return
        view = self.ep.view(rec)  # arrays the episode replaces, never changes in place
        if self.defer_log:
            self._views.append(view)
        else:
            self.log.iteration(view)

    def flush_log(self) -> None:
        """Write the iterations whose logging was deferred past the answer."""
        views, self._views = self._views, []
        if self.log is not None:
            for view in views:
                self.log.iteration(view)

    # -------------------------------------------------------------- requests

    def normalise(self, obs: ObservationArrays) -> tuple[dict[str, Any], list[Decoded]]:
        """Check an observation against the session; its normalised record (lattice
        ids and labels per pose, the deviation's vertex) and the arrays the record's
        readings decode to (poses in order, then the deviation's). Raises
        :class:`Rejected` (422 naming the field, or 409) before anything changes."""
        self._ignored = 0
        self._decoded = []
        try:
            record = self._normalise(obs)
        except SnapError as exc:
            raise Rejected(_error(422, exc.field, exc.message)) from None
        record["ignored"] = self._ignored
        return record, self._decoded

    def _normalise(self, obs: ObservationArrays) -> dict[str, Any]:
        lim = self.limits
        if self.ep.done or self.segment is None:
            raise Rejected(_error(409, "seq", f"the session is over ({self.ep.stop_reason})"))
        seg = self.segment
        if obs.segment is not None and obs.segment != seg.iteration:
            raise Rejected(
                _error(
                    409,
                    "segment",
                    f"reports on segment {obs.segment} but the current segment is {seg.iteration}",
                )
            )
        if obs.simulate:
            if obs.poses or obs.deviation is not None:
                raise Rejected(
                    _error(422, "simulate", "give simulate or poses/deviation, not both")
                )
            if not self.has_truth:
                raise Rejected(
                    _error(422, "simulate", "this session has no ground truth to sense against")
                )
            return {"seq": obs.seq, "simulate": True}
        if not obs.poses and obs.deviation is None:
            raise Rejected(
                _error(422, "poses", "report the visited poses, a deviation, or simulate: true")
            )
        n_poses = seg.n_poses
        if len(obs.poses) > min(n_poses, lim.max_poses):
            raise Rejected(
                _error(
                    422,
                    "poses",
                    f"{len(obs.poses)} poses reported; the segment has {n_poses} "
                    f"(at most {lim.max_poses} per observation, "
                    "ANATOMAP_SESSION_MAX_POSES)",
                )
            )
        total = sum(p.n_points for p in obs.poses)
        total += obs.deviation.n_points if obs.deviation is not None else 0
        if total > lim.max_points:
            raise Rejected(
                _error(
                    422,
                    "poses",
                    f"{total} points in this observation; at most {lim.max_points} "
                    "(ANATOMAP_SESSION_MAX_POINTS)",
                )
            )
        dev = obs.deviation
        readings = list(obs.poses) + ([dev] if dev is not None else [])
        snapper = Snapper(self.scenario, self.world, lim.snap_tolerance_mm, readings)
        poses = []
        for k, pose in enumerate(obs.poses):
            if pose.index != k:
                raise Rejected(
                    _error(
                        422,
                        f"poses.{k}.index",
                        f"expected {k}, got {pose.index}: the visited poses are the "
                        "segment's poses in order, from the first",
                    )
                )
            poses.append(self._snap(snapper, k, f"poses.{k}"))
        record: dict[str, Any] = {"seq": obs.seq, "poses": poses}
        ends_inside = 0 < len(poses) < n_poses and not _ends_on_vertex(seg, len(poses))
        if dev is not None or ends_inside:
            w = self.truth_world
            if dev is not None:
                assert dev.position_mm is not None
                position = np.asarray(dev.position_mm, dtype=np.float64)
            else:
                apexes, _, _ = seg.poses(w)
                position = apexes[len(poses) - 1]
            dist, vertex = w.vertex_tree.query(position)
            if dist > lim.deviation_tolerance_mm:
                raise Rejected(
                    _error(
                        422,
                        "deviation.position_mm",
                        f"{dist:.1f} mm from the nearest workspace vertex (tolerance "
                        f"{lim.deviation_tolerance_mm:g} mm, "
                        "ANATOMAP_SESSION_DEVIATION_TOLERANCE_MM)",
                    )
                )
            entry: dict[str, Any] = {"vertex": int(vertex), "position_mm": position.tolist()}
            if dev is not None and (dev.n_points or dev.has_labels):
                entry.update(self._snap(snapper, len(obs.poses), "deviation"))
            record["deviation"] = entry
        return record

    def _snap(self, snapper: Snapper, k: int, where: str) -> dict[str, Any]:
        entry, decoded, ignored = snapper.entry(k, where)
        self._decoded.append(decoded)
        self._ignored += ignored
        return entry

    # -------------------------------------------------------------- answers

    def summary(self) -> dict[str, Any]:
        ep = self.ep
        frac = ep.last_residual_fraction
        return {
            "iteration": ep.iteration,
            "max_ei": float(ep.g.max()) if len(ep.g) else 0.0,
            "residual_fraction": float(frac) if math.isfinite(frac) else 1.0,
            "arc_length_mm": float(ep.length_mm),
            "observed_points": int(ep.observed.sum()),
            "detection_fraction": float(ep.detection) if self.has_truth else None,
        }

    def segment_doc(self) -> dict[str, Any] | None:
        seg = self.segment
        if seg is None:
            return None
        w = self.truth_world
        apexes, axes, _ = seg.poses(w)
        vp = w.positions_mm[seg.vertices]
        return {
            "iteration": seg.iteration,
            "goal": seg.goal,
            "vertices": seg.vertices,
            "steps": seg.steps,
            "positions_mm": apexes.tolist(),
            "positions_m": (apexes * MM).tolist(),
            "axes": axes.tolist(),
            "vertex_positions_mm": vp.tolist(),
            "vertex_positions_m": (vp * MM).tolist(),
        }

    def step_doc(self, seq: int | None, ignored: int = 0) -> dict[str, Any]:
        return {
            "id": self.id,
            "seq": seq,
            "segment": self.segment_doc(),
            "summary": self.summary(),
            "done": self.ep.done,
            "stop_reason": self.ep.stop_reason,
            "ignored_points": ignored,
        }

    def public(self) -> dict[str, Any]:
        base = f"/sessions/{self.id}"
        links = {
            "self": base,
            "observations": f"{base}/observations",
            "map": f"{base}/map",
            "events": f"{base}/events",
            "log": f"{base}/log.mcap",
        }
        if self.has_truth:
            links["result"] = f"{base}/result"
        return {
            **self.step_doc(self.last_seq),
            "state": "done" if self.ep.done else "active",
            "scenario_id": self.spec.get("scenario_id"),
            "method": self.method,
            "seed": self.seed,
            "start_vertex": self.start,
            "created_at": self.created_at,
            "last_seq": self.last_seq,
            "path": [int(v) for v in self.ep.path],
            "config": self.spec["config"],
            "links": links,
        }

    def map_answer(self, npz: bool) -> Answer:
        ep = self.ep
        pts = self.world.query_points_mm
        if npz:
            buf = io.BytesIO()
            np.savez_compressed(
                buf,
                query_points_mm=pts,
                occupancy=ep.occ,
                std=ep.std,
                ei=ep.ei,
                observed=ep.observed,
                g=ep.g,
            )
            return Answer(200, buf.getvalue(), "application/x-npz")
        doc = {
            "id": self.id,
            "iteration": ep.iteration,
            "lattice_mm": float(self.world.lattice.spacing_mm),
            "query_points_mm": pts.tolist(),
            "occupancy": ep.occ.tolist(),
            "std": ep.std.tolist(),
            "ei": ep.ei.tolist(),
            "observed": ep.observed.tolist(),
        }
        return Answer.json(200, doc)

    def result(self) -> Answer:
        """The trial record (the ``results.json`` trial format) of a finished session
        with truth (detection and AUPRC need it)."""
        if not self.has_truth:
            return _error(409, "result", "a session without truth has no trial record")
        if not self.ep.done:
            return _error(409, "result", "the session is not done yet")
        if self._result is None:
            res = self.ep.result(method=self.method, seed=self.seed)
            self._result = trial_record(res, 0)
        return Answer.json(200, self._result)

    def append_observation(self, line: bytes) -> None:
        """Append one line to the observation log and wait until it is on disk
        (``fdatasync``: the data and the file's size; the file is kept open)."""
        if self._obs_fd is None:
            path = self.files.observations
            created = not path.exists()
            self._obs_fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            if created:  # the new name is durable too
                dir_fd = os.open(self.files.dir, os.O_RDONLY)
                try:
                    os.fsync(dir_fd)
                finally:
                    os.close(dir_fd)
        view = memoryview(line)
        while view:
            view = view[os.write(self._obs_fd, view) :]
        os.fdatasync(self._obs_fd)

    def close(self) -> None:
        if self._obs_fd is not None:
            os.close(self._obs_fd)
            self._obs_fd = None
        self.flush_log()
        if self.log is not None:
            self.log.close()
            self.log = None


def snap_reading(
    scenario: Scenario, world: World, limits: Limits, reading: Reading, where: str
) -> tuple[dict[str, Any], int]:
    """A reading (the start reading) snapped onto the query lattice: its normalised
    record and the number of its points outside the mapped tissue. Raises
    :class:`ConfigError` (a 422 naming the field) for a point it refuses."""
    snapper = Snapper(scenario, world, limits.snap_tolerance_mm, [reading_arrays(reading)])
    try:
        entry, _, ignored = snapper.entry(0, where)
    except SnapError as exc:
        raise ConfigError(str(exc)) from None
    return entry, ignored


def _ends_on_vertex(seg: Segment, n_visited: int) -> bool:
    return n_visited in set(np.cumsum(seg.steps).tolist())


def _decode(item: dict[str, Any] | None) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """A pose's lattice ids and readings (tumor probabilities; labels as 0 or 1)."""
    if not item:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float64)
    ids = np.asarray(item.get("ids", []), dtype=np.int64)
    if "p" in item:
        return ids, np.asarray(item["p"], dtype=np.float64)
    labels = np.frombuffer(str(item.get("labels", "")).encode(), dtype=np.uint8) == ord("1")
    return ids, labels.astype(np.float64)


def _answer_hash(doc: dict[str, Any]) -> str:
    return hashlib.sha256(_dumps(doc)).hexdigest()


# ----------------------------------------------------------------------------- lifecycle


def normalise_start(spec: dict[str, Any], store: Path, limits: Limits) -> dict[str, Any]:
    """Resolve the start vertex and snap the start reading (creation, before any file)."""
    config = EpisodeConfig.from_dict(spec["config"])
    if spec.get("scenario_id") is not None:
        scenario = _stored_scenario(store, spec["scenario_id"])
    else:
        if config.stop.rule != "map":
            raise ConfigError(
                'config.stop.rule: a session without truth needs the "map" stop rule '
                "(the detection target is unknown)"
            )
        scenario = inline_scenario(spec, config)
    world = build_world(scenario, config)
    n = world.graph.n
    if spec.get("start_vertex") is not None:
        if spec["start_vertex"] >= n:
            raise ConfigError(f"start_vertex {spec['start_vertex']} is out of range (0..{n - 1})")
    elif spec.get("start_position_mm") is not None:
        dist, vertex = world.vertex_tree.query(np.asarray(spec["start_position_mm"]))
        if dist > limits.deviation_tolerance_mm:
            raise ConfigError(
                f"start_position_mm: {dist:.1f} mm from the nearest workspace vertex "
                f"(tolerance {limits.deviation_tolerance_mm:g} mm)"
            )
        spec["start_vertex"] = int(vertex)
    else:
        spec["start_vertex"] = start_vertex_for(scenario, int(spec["seed"]))
    spec.pop("start_position_mm", None)
    reading = spec.pop("start_reading", None)
    if reading is not None:
        spec["start_reading"], _ = snap_reading(
            scenario, world, limits, Reading.model_validate(reading), "start_reading"
        )
    return spec


def create_session(
    root: Path, session_id: str, spec: dict[str, Any], store: Path, limits: Limits
) -> LiveSession:
    """Validate, write ``session.json`` atomically, open the episode (→ first segment)."""
    spec = normalise_start(spec, store, limits)
    spec["created_at"] = time.time()
    files = SessionFiles(root / session_id)
    files.dir.mkdir(parents=True, exist_ok=False)
    try:
        atomic_write_json(files.spec, spec)
        session = LiveSession(session_id, files, spec, store, limits)
    except BaseException:
        import shutil

        shutil.rmtree(files.dir, ignore_errors=True)
        raise
    _open_log(session, replay=False)
    append_event(files.events, {"type": "state", "state": "active", **session.step_doc(None)})
    if session.ep.done:
        append_event(files.events, {"type": "state", "state": "done"})
    return session


def load_session(root: Path, session_id: str, store: Path, limits: Limits) -> LiveSession:
    """Rebuild a session from its files: open it as created, replay the log."""
    files = SessionFiles(root / session_id)
    try:
        spec = json.loads(files.spec.read_text())
    except FileNotFoundError:
        raise SessionMissing(f"no session {session_id!r}") from None
    session = LiveSession(session_id, files, spec, store, limits)
    _open_log(session, replay=True)
    repair(files.observations)
    try:
        lines = files.observations.read_bytes().splitlines()
    except FileNotFoundError:
        lines = []
    for line in lines:
        entry = orjson.loads(line)
        session.apply(entry["record"])
        seq = int(entry["seq"])
        doc = session.step_doc(seq, int(entry["record"].get("ignored", 0)))
        if _answer_hash(doc) != entry.get("answer"):
            raise ScenarioError(
                f"session {session_id}: replaying seq {seq} gave a different answer than "
                "the one logged (the scenario or the code changed since)"
            )
        session.answers[seq] = (entry["sha256"], _dumps(doc))
        session.last_seq = seq
    return session


def _open_log(session: LiveSession, *, replay: bool) -> None:
    log = McapLog(session.files.mcap)
    log.start(
        session.scenario,
        {
            "session_id": session.id,
            "scenario_id": str(session.spec.get("scenario_id")),
            "method": session.method,
            "seed": str(session.seed),
        },
    )
    session.log = log
    for rec in session.ep.records:  # iterations closed while the session was opened
        log.iteration(session.ep.view(rec))


class SessionMissing(LookupError):
    """No such session on disk."""


def observe(session: LiveSession, raw: bytes) -> Answer:
    """``POST /sessions/{id}/observations``: validate, apply, log durably, answer.

    A ``seq`` already applied returns the answer it got then (409 if the body differs);
    a lower one never applied is a 409. Nothing changes before the record is valid; the
    log line is on disk (``fdatasync``) before the answer leaves."""
    t0 = time.perf_counter()
    sha = hashlib.sha256(raw).hexdigest()
    try:
        obs = parse_observation(raw, keep=session.spent)
    except ValidationError as exc:
        errors = [{**e, "loc": ("body", *e.get("loc", ()))} for e in exc.errors()]
        return Answer.json(422, validation_body(errors))
    t1 = time.perf_counter()
    seq = obs.seq
    if seq in session.answers:
        known_sha, body = session.answers[seq]
        if known_sha != sha:
            return _error(409, "seq", f"seq {seq} was applied with a different body")
        return Answer(200, body)
    if session.last_seq is not None and seq <= session.last_seq:
        return _error(409, "seq", f"seq {seq} is not after the last applied seq {session.last_seq}")
    try:
        record, decoded = session.normalise(obs)
    except Rejected as rej:
        return rej.answer
    t2 = time.perf_counter()
    session.defer_log = True
    try:
        session.apply(record, decoded)
    finally:
        session.defer_log = False
    t3 = time.perf_counter()
    body = _dumps(session.step_doc(seq, record["ignored"]))
    t4 = time.perf_counter()
    entry = {
        "seq": seq,
        "sha256": sha,
        "answer": hashlib.sha256(body).hexdigest(),
        "record": record,
        "t": time.time(),
    }
    session.append_observation(orjson.dumps(entry) + b"\n")
    session.answers[seq] = (sha, body)
    session.last_seq = seq
    t5 = time.perf_counter()
    plan = session.plan_s
    parts = {
        "parse": t1 - t0,
        "check": t2 - t1,
        "step": t3 - t2 - plan,
        "plan": plan,
        "answer": t4 - t3,
        "log": t5 - t4,
    }
    timing = ", ".join(f"{k};dur={v * 1e3:.2f}" for k, v in parts.items())
    return Answer(200, body, timing=timing)


def after_observe(session: LiveSession) -> Callable[[], None]:
    """The work that can follow an observation's answer: freeing the parsed body, the
    MCAP log of its iterations and the SSE events. What it writes is taken now (in the
    request's thread: the deferred iteration views, whose arrays the episode replaces
    and never changes in place, the last record, the state); the returned function
    writes it, later and possibly in another thread, which must be done before the
    session's log is used again (:class:`anatomap.service.sessionproc.Host` drains)."""
    views, session._views = session._views, []
    spent, session.spent = session.spent, []
    ep = session.ep
    log, events = session.log, session.files.events
    last = ep.records[-1] if ep.records else None
    done, stop_reason = ep.done, ep.stop_reason

    def run() -> None:
        spent.clear()
        if log is not None:
            for view in views:
                log.iteration(view)
        if last is not None:
            append_event(events, {"type": "iteration", **_jsonable(dataclasses.asdict(last))})
        if done:
            append_event(events, {"type": "state", "state": "done", "stop_reason": stop_reason})

    return run


def _jsonable(doc: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = json.loads(json.dumps(doc, default=_plain))
    return out
