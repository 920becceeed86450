"""Observation bodies → arrays, and reported points → query-lattice ids.

A paper-scale observation (``POST /sessions/{id}/observations``) carries about 10⁴
points, some 0.7 MB of JSON. Validating it with the pydantic model
(:class:`~anatomap.service.sessions_models.ObservationIn`) builds and checks one Python
object per coordinate (~10 ms), and turning those into arrays and snapping them pose by
pose cost as much again: a third of a step. Here:

- :func:`parse_observation` parses the body with orjson and checks it with whole-list
  type tests and numpy. It is a fast path only: a body it accepts is one the model
  accepts, with the same values; anything else (a wrong type, a missing or unknown key, a
  NaN, a number out of range, a length mismatch, invalid JSON) goes through the model,
  whose 422 names the field (or, should the model accept it, whose values are used).
- :class:`Snapper` snaps the points of all poses onto the query lattice at once
  (``rint`` of the lattice coordinates, one vectorised pass), and refuses a point outside
  the anatomy box or farther than the snap tolerance from the lattice, naming the first
  such point of the first pose that has one, as the pose-by-pose check did.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson
from numpy.typing import NDArray

from anatomap.planner.scenario import Scenario
from anatomap.planner.sensing.world import World
from anatomap.service.sessions_models import DeviationIn, ObservationIn, Reading

__all__ = [
    "ObservationArrays",
    "ReadingArrays",
    "SnapError",
    "Snapper",
    "parse_observation",
    "reading_arrays",
]

_OBS_KEYS = frozenset({"seq", "segment", "simulate", "poses", "deviation"})
_READING_KEYS = frozenset({"points_mm", "lattice_ids", "labels", "probabilities"})
_POSE_KEYS = _READING_KEYS | {"index"}
_DEVIATION_KEYS = _READING_KEYS | {"position_mm"}
_NUMBER = frozenset({int, float})
# The model's bounds (sessions_models): seq, segment, PoseReading.index, lattice ids.
_MAX_SEQ = 2**53
_MAX_SEGMENT = 10_000_000
_MAX_INDEX = 1_000_000
_MAX_LATTICE_ID = 100_000_000


@dataclass(frozen=True)
class ReadingArrays:
    """One pose's reading as arrays.

    ``points_mm``: (n, 3) float64, RAS+ mm ((0, 3) when ``lattice_ids`` is given);
    ``lattice_ids``: (n,) int64 or None; ``values``: (n,) float64, the labels as 0/1 or
    the tumor probabilities, or None when neither was given; ``soft``: probabilities
    were given; ``index``: the pose's index (poses); ``position_mm``: (3,) float64
    (deviations)."""

    points_mm: NDArray[np.float64]
    lattice_ids: NDArray[np.int64] | None
    values: NDArray[np.float64] | None
    soft: bool
    index: int = 0
    position_mm: NDArray[np.float64] | None = None

    @property
    def n_points(self) -> int:
        ids = self.lattice_ids
        return len(self.points_mm) + (0 if ids is None else len(ids))

    @property
    def has_labels(self) -> bool:
        return self.values is not None and not self.soft


@dataclass(frozen=True)
class ObservationArrays:
    """An observation body, validated (the fields of :class:`ObservationIn`)."""

    seq: int
    segment: int | None
    simulate: bool
    poses: list[ReadingArrays]
    deviation: ReadingArrays | None


def parse_observation(raw: bytes, keep: list[Any] | None = None) -> ObservationArrays:
    """The observation in ``raw``; raises pydantic's ``ValidationError`` (the 422's
    errors, naming the field) when the body is not a valid observation. ``keep``: where
    to put the parsed document (tens of thousands of Python objects) rather than free it
    here, so the caller can free it after answering."""
    fast = _fast(raw, keep)
    if fast is not None:
        return fast
    return _from_model(ObservationIn.model_validate_json(raw))


# ----------------------------------------------------------------------------- fast path


def _fast(raw: bytes, keep: list[Any] | None = None) -> ObservationArrays | None:
    """The observation if the fast checks accept it, else None (the model decides).

    The number lists become arrays in one pass in C (``np.fromiter`` for the points,
    numpy's type inference for the rest): a list holding anything but numbers (a null,
    a nested list, a ragged row, an object) gives no finite float or integer array and
    is refused. Two things numpy would take for numbers are excluded by counting
    tokens in the body: JSON's booleans (exactly as many ``true``/``false`` as the
    labels and ``simulate`` hold) and strings (exactly two ``"`` per key: an accepted
    body has no string values)."""
    try:
        doc = orjson.loads(raw)
    except orjson.JSONDecodeError:
        return None
    if keep is not None:
        keep.append(doc)
    if type(doc) is not dict or not _OBS_KEYS.issuperset(doc):
        return None
    seq = doc.get("seq")
    if type(seq) is not int or not _int_in(seq, _MAX_SEQ):
        return None
    segment = doc.get("segment")
    if segment is not None and not _int_in(segment, _MAX_SEGMENT):
        return None
    simulate = doc.get("simulate", False)
    if type(simulate) is not bool:
        return None
    bools = int("simulate" in doc)
    keys = len(doc)
    poses_in = doc.get("poses", [])
    if type(poses_in) is not list:
        return None
    poses = []
    for item in poses_in:
        if type(item) is not dict or not _POSE_KEYS.issuperset(item):
            return None
        index = item.get("index")
        if not _int_in(index, _MAX_INDEX):
            return None
        got = _reading(item, index=index)
        if got is None:
            return None
        poses.append(got)
        bools += len(item.get("labels") or ())
        keys += len(item)
    deviation = None
    dev = doc.get("deviation")
    if dev is not None:
        if type(dev) is not dict or not _DEVIATION_KEYS.issuperset(dev):
            return None
        pos = _numbers(dev.get("position_mm"), 1)
        if pos is None or pos.shape != (3,):
            return None
        deviation = _reading(dev, position_mm=pos)
        if deviation is None:
            return None
        bools += len(dev.get("labels") or ())
        keys += len(dev)
    if raw.count(b'"') != 2 * keys or raw.count(b"true") + raw.count(b"false") != bools:
        return None
    return ObservationArrays(seq, segment, simulate, poses, deviation)


def _int_in(x: Any, hi: int) -> bool:
    return type(x) is int and 0 <= x <= hi


def _array(xs: Any) -> NDArray[Any] | None:
    """``np.array(xs)`` of a JSON list, or None when numpy refuses it (ragged rows)."""
    if type(xs) is not list:
        return None
    try:
        return np.array(xs)
    except (ValueError, OverflowError):
        return None


def _numbers(xs: Any, ndim: int) -> NDArray[np.float64] | None:
    """A JSON list of finite numbers (``ndim`` 1) or of rows of them (2) as float64
    (booleans pass here: the caller's token count refuses them)."""
    arr = _array(xs)
    if arr is None:
        return None
    if arr.size == 0 and arr.ndim == 1:
        return np.zeros((0, 3) if ndim == 2 else 0, dtype=np.float64)
    if arr.ndim != ndim or arr.dtype not in (_F64, _I64, _BOOL):
        return None
    out = arr.astype(np.float64)
    return out if np.isfinite(out).all() else None


_F64, _I64, _BOOL = np.dtype(np.float64), np.dtype(np.int64), np.dtype(np.bool_)


def _points(xs: Any) -> NDArray[np.float64] | None:
    """A JSON list of 3-lists of finite numbers as (n, 3) float64 (booleans and strings
    pass here: the caller's token counts refuse them; a null becomes NaN, refused)."""
    if type(xs) is not list:
        return None
    if not xs:
        return np.zeros((0, 3), dtype=np.float64)
    try:
        if set(map(len, xs)) != {3}:
            return None
        out = np.fromiter(itertools.chain.from_iterable(xs), np.float64, 3 * len(xs))
    except (TypeError, ValueError, OverflowError):
        return None
    return out.reshape(-1, 3) if np.isfinite(out).all() else None


def _reading(item: dict[str, Any], **extra: Any) -> ReadingArrays | None:
    """A reading's arrays if its fields and the model's cross-checks pass, else None."""
    points = _points(item.get("points_mm", []))
    if points is None:
        return None
    ids = None
    ids_in = item.get("lattice_ids")
    if ids_in is not None:
        arr = _array(ids_in)
        if arr is None or arr.ndim != 1 or len(points):
            return None
        if arr.size == 0:
            ids = np.zeros(0, dtype=np.int64)
        elif arr.dtype in (_I64, _BOOL) and arr.min() >= 0 and arr.max() <= _MAX_LATTICE_ID:
            ids = arr.astype(np.int64)
        else:
            return None
    labels_in, probs_in = item.get("labels"), item.get("probabilities")
    if labels_in is not None and probs_in is not None:
        return None
    values = None
    if labels_in is not None:
        arr = _array(labels_in)
        if arr is None or arr.ndim != 1 or (arr.size and arr.dtype != _BOOL):
            return None
        values = arr.astype(np.float64)
    elif probs_in is not None:
        values = _numbers(probs_in, 1)
        if values is None or np.any(values < 0.0) or np.any(values > 1.0):
            return None
    n = len(points) if ids is None else len(ids)
    if (values is None and n) or (values is not None and len(values) != n):
        return None
    return ReadingArrays(points, ids, values, probs_in is not None, **extra)


# ----------------------------------------------------------------------------- model path


def reading_arrays(reading: Reading, **extra: Any) -> ReadingArrays:
    """A validated model reading as arrays (the model path, and start readings)."""
    if reading.labels is not None:
        values: NDArray[np.float64] | None = np.asarray(reading.labels, dtype=np.float64)
    elif reading.probabilities is not None:
        values = np.asarray(reading.probabilities, dtype=np.float64)
    else:
        values = None
    return ReadingArrays(
        np.asarray(reading.points_mm, dtype=np.float64).reshape(-1, 3),
        None
        if reading.lattice_ids is None
        else np.asarray(reading.lattice_ids, dtype=np.int64).reshape(-1),
        None if values is None else values.reshape(-1),
        reading.probabilities is not None,
        **extra,
    )


def _from_model(obs: ObservationIn) -> ObservationArrays:
    dev: DeviationIn | None = obs.deviation
    return ObservationArrays(
        obs.seq,
        obs.segment,
        obs.simulate,
        [reading_arrays(p, index=p.index) for p in obs.poses],
        None
        if dev is None
        else reading_arrays(dev, position_mm=np.asarray(dev.position_mm, dtype=np.float64)),
    )


# ----------------------------------------------------------------------------- snapping


class SnapError(ValueError):
    """A reported point refused: ``field`` (``poses.3.points_mm.17``) and why."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class Snapper:
    """The points of several readings snapped onto the query lattice in one pass.

    ``readings`` in report order; :meth:`entry` then gives each one's normalised record
    (raising :class:`SnapError` for its first bad point), so the caller checks the poses
    in order and the first error named is the one a pose-by-pose check names."""

    def __init__(
        self,
        scenario: Scenario,
        world: World,
        snap_tolerance_mm: float,
        readings: list[ReadingArrays],
    ) -> None:
        self.scenario = scenario
        self.world = world
        self.tolerance_mm = float(snap_tolerance_mm)
        with_points = [r.points_mm for r in readings if r.lattice_ids is None]
        counts = [len(p) for p in with_points]
        self._start: dict[int, int] = {}
        at = 0
        for k, r in enumerate(readings):
            if r.lattice_ids is None:
                self._start[k] = at
                at += len(r.points_mm)
        pts = np.concatenate(with_points) if counts else np.zeros((0, 3))
        a = scenario.anatomy
        self._outside = np.any((pts < a.box_min_mm) | (pts > a.box_max_mm), axis=1)
        lat = world.lattice
        # Points outside the box are refused; put them at the origin so that the cell
        # arithmetic stays finite.
        safe = np.where(self._outside[:, None], lat.origin_mm, pts) if self._outside.any() else pts
        cell = np.rint((safe - lat.origin_mm) / lat.spacing_mm).astype(np.int64)
        self._off = np.linalg.norm(safe - (lat.origin_mm + cell * lat.spacing_mm), axis=1)
        self._far = self._off > self.tolerance_mm
        shape = np.array(lat.ids.shape)
        inside = np.all((cell >= 0) & (cell < shape), axis=1)
        ids = np.full(len(pts), -1, dtype=np.int64)
        c = cell[inside]
        ids[inside] = lat.ids[c[:, 0], c[:, 1], c[:, 2]]
        self._ids = ids
        self._pts = pts
        self._any_bad = bool(self._outside.any() or self._far.any())
        self.readings = readings

    def entry(self, k: int, where: str) -> tuple[dict[str, Any], Decoded, int]:
        """Reading ``k``'s normalised record (lattice ids, and labels as a 0/1 string or
        probabilities), its arrays (ids, readings: what the log's record decodes to) and
        the number of its points outside the mapped tissue (ignored)."""
        r = self.readings[k]
        values = r.values if r.values is not None else np.zeros(0, dtype=np.float64)
        if r.lattice_ids is not None:
            ids = r.lattice_ids
            n_query = len(self.world.query_points_mm)
            bad = np.flatnonzero(ids >= n_query)
            if len(bad):
                j = int(bad[0])
                raise SnapError(
                    f"{where}.lattice_ids.{j}",
                    f"{int(ids[j])} is not a query-lattice id (0..{n_query - 1})",
                )
            ids, first = np.unique(ids, return_index=True)
            return (*_entry(ids, values[first], r.soft), 0)
        lo = self._start[k]
        sl = slice(lo, lo + len(r.points_mm))
        if self._any_bad:
            self._check(sl, where)
        ids = self._ids[sl]
        keep = ids >= 0
        ids, values = ids[keep], values[keep]
        # one observation per lattice point and pose (as the simulated sensor reports)
        ids, first = np.unique(ids, return_index=True)
        return (*_entry(ids, values[first], r.soft), int((~keep).sum()))

    def _check(self, sl: slice, where: str) -> None:
        outside = np.flatnonzero(self._outside[sl])
        if len(outside):
            a = self.scenario.anatomy
            j = int(outside[0])
            pt = self._pts[sl][j]
            raise SnapError(
                f"{where}.points_mm.{j}",
                f"point {[round(float(x), 3) for x in pt]} is outside the anatomy "
                f"box {a.box_min_mm.tolist()}..{a.box_max_mm.tolist()} "
                f"({len(outside)} such points)",
            )
        far = np.flatnonzero(self._far[sl])
        if len(far):
            j = int(far[0])
            raise SnapError(
                f"{where}.points_mm.{j}",
                f"not on the query lattice: {self._off[sl][j]:.2f} mm from the nearest "
                f"lattice point (tolerance {self.tolerance_mm:g} mm, "
                "ANATOMAP_SESSION_SNAP_TOLERANCE_MM; GET /sessions/{id}/map lists it)",
            )


#: A pose's lattice ids (int64) and readings (float64: tumor probabilities, labels 0/1).
Decoded = tuple[NDArray[np.int64], NDArray[np.float64]]


def _entry(
    ids: NDArray[np.int64], readings: NDArray[np.float64], soft: bool
) -> tuple[dict[str, Any], Decoded]:
    """A pose's normalised record (lattice ids, and labels as a 0/1 string or the
    probabilities) and the arrays it decodes to."""
    if soft:
        values = np.array(readings, dtype=np.float64)
        return {"ids": ids.tolist(), "p": values.tolist()}, (ids, values)
    hit = readings > 0.5
    labels = np.where(hit, ord("1"), ord("0")).astype(np.uint8).tobytes().decode("ascii")
    return {"ids": ids.tolist(), "labels": labels}, (ids, hit.astype(np.float64))
