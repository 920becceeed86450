"""The observation fast path (:mod:`anatomap.service.sessions_input`) against the model.

The fast path may only accept what :class:`ObservationIn` accepts, with the same values;
everything else falls back to the model (whose 422 names the field). Snapping all poses
at once must give the pose-by-pose records and name the same first bad point.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from anatomap.planner.sensing.world import build_world
from anatomap.planner.testing import tiny_config, tiny_scenario
from anatomap.service.sessions import Limits, snap_reading
from anatomap.service.sessions_input import (
    ObservationArrays,
    ReadingArrays,
    SnapError,
    Snapper,
    _fast,
    _from_model,
    parse_observation,
)
from anatomap.service.sessions_models import ObservationIn, Reading


def _same_reading(a: ReadingArrays | None, b: ReadingArrays | None) -> None:
    assert (a is None) == (b is None)
    if a is None or b is None:
        return
    np.testing.assert_array_equal(a.points_mm, b.points_mm, strict=True)
    assert (a.lattice_ids is None) == (b.lattice_ids is None)
    if a.lattice_ids is not None:
        np.testing.assert_array_equal(a.lattice_ids, b.lattice_ids, strict=True)
    assert (a.values is None) == (b.values is None)
    if a.values is not None:
        np.testing.assert_array_equal(a.values, b.values, strict=True)
    assert (a.soft, a.index) == (b.soft, b.index)
    assert (a.position_mm is None) == (b.position_mm is None)
    if a.position_mm is not None:
        np.testing.assert_array_equal(a.position_mm, b.position_mm, strict=True)


def _same(a: ObservationArrays, b: ObservationArrays) -> None:
    assert (a.seq, a.segment, a.simulate, len(a.poses)) == (
        b.seq,
        b.segment,
        b.simulate,
        len(b.poses),
    )
    for pa, pb in zip(a.poses, b.poses, strict=True):
        _same_reading(pa, pb)
    _same_reading(a.deviation, b.deviation)


def _check(raw: bytes) -> None:
    """Fast accepts ⇒ the model accepts with the same values; parse_observation
    equals the model either way."""
    try:
        model: ObservationIn | None = ObservationIn.model_validate_json(raw)
    except ValidationError:
        model = None
    fast = _fast(raw)
    if fast is not None:
        assert model is not None, raw[:300]
        _same(fast, _from_model(model))
    if model is None:
        with pytest.raises(ValidationError):
            parse_observation(raw)
    else:
        _same(parse_observation(raw), _from_model(model))


def _good() -> dict[str, Any]:
    return {
        "seq": 3,
        "segment": 2,
        "poses": [
            {"index": 0, "points_mm": [[1.0, 2.5, -3.25], [4, 5, 6]], "labels": [True, False]},
            {"index": 1, "lattice_ids": [7, 3, 7], "probabilities": [0.25, 1, 0]},
            {"index": 2, "points_mm": [], "labels": []},
            {"index": 3},
        ],
        "deviation": {
            "position_mm": [1, 2.0, 3e1],
            "points_mm": [[0.5, 0.5, 0.5]],
            "labels": [True],
        },
    }


# Hand-picked bodies: each must be accepted by both paths or refused by the model.
_CASES: list[Any] = [
    _good(),
    {"seq": 0, "simulate": True},
    {"seq": 0, "simulate": False, "segment": None, "deviation": None},
    {**_good(), "seq": True},
    {**_good(), "seq": 1.0},
    {**_good(), "seq": -1},
    {**_good(), "seq": 2**53 + 1},
    {**_good(), "seq": "3"},
    {**_good(), "segment": 10_000_001},
    {**_good(), "simulate": 1},
    {**_good(), "simulate": None},
    {**_good(), "poses": None},
    {**_good(), "poses": {}},
    {**_good(), "speed": 3},
    {**_good(), "deviation": {"position_mm": [1, 2]}},
    {**_good(), "deviation": {"position_mm": [1, 2, True]}},
    {**_good(), "deviation": {"position_mm": [1, 2, "3"]}},
    {**_good(), "deviation": {"position_mm": [1, 2, None]}},
    {**_good(), "deviation": {"points_mm": [[1, 2, 3]], "labels": [True]}},
    [1, 2, 3],
    "seq",
    None,
]
_POSE_CHANGES: list[dict[str, Any]] = [
    {"index": True},
    {"index": -1},
    {"index": 1.0},
    {"index": None},
    {"points_mm": None},
    {"points_mm": [[1, 2, 3], [4, 5]], "labels": [True, True]},
    {"points_mm": [[1, 2, 3, 4]], "labels": [True]},
    {"points_mm": [[1, 2, True]], "labels": [True]},
    {"points_mm": [[1, 2, "3"]], "labels": [True]},
    {"points_mm": [[1, 2, None]], "labels": [True]},
    {"points_mm": [[1, 2, [3]]], "labels": [True]},
    {"points_mm": [[1, 2, {}]], "labels": [True]},
    {"points_mm": ["abc"], "labels": [True]},
    {"points_mm": [{"a": 1, "b": 2, "c": 3}], "labels": [True]},
    {"points_mm": [1, 2, 3], "labels": [True]},
    {"points_mm": [[1, 2, 1e308]], "labels": [True]},
    {"points_mm": [[1, 2, 3]], "labels": [1]},
    {"points_mm": [[1, 2, 3]], "labels": ["true"]},
    {"points_mm": [[1, 2, 3]], "labels": [None]},
    {"points_mm": [[1, 2, 3]], "labels": [True, False]},
    {"points_mm": [[1, 2, 3]]},
    {"points_mm": [[1, 2, 3]], "labels": [True], "probabilities": [0.5]},
    {"points_mm": [[1, 2, 3]], "probabilities": [1.5]},
    {"points_mm": [[1, 2, 3]], "probabilities": [-0.0]},
    {"points_mm": [[1, 2, 3]], "probabilities": [True]},
    {"points_mm": [[1, 2, 3]], "probabilities": [None]},
    {"points_mm": [[1, 2, 3]], "lattice_ids": [1], "labels": [True]},
    {"points_mm": [], "lattice_ids": [1], "labels": [True]},
    {"lattice_ids": [1.0], "labels": [True]},
    {"lattice_ids": [True], "labels": [True]},
    {"lattice_ids": [-1], "labels": [True]},
    {"lattice_ids": [100_000_001], "labels": [True]},
    {"lattice_ids": [2**63], "labels": [True]},
    {"lattice_ids": ["1"], "labels": [True]},
    {"lattice_ids": [[1]], "labels": [True]},
    {"lattice_ids": [], "labels": None},
    {"colour": "red"},
]


def _raw(doc: Any) -> bytes:
    return json.dumps(doc, separators=(",", ":")).encode()


@pytest.mark.parametrize("doc", _CASES)
def test_fast_path_agrees_with_the_model(doc: Any) -> None:
    _check(_raw(doc))


_READING_KEYS = {"points_mm", "lattice_ids", "labels", "probabilities"}


@pytest.mark.parametrize("change", _POSE_CHANGES)
def test_fast_path_agrees_with_the_model_on_readings(change: dict[str, Any]) -> None:
    for where in (0, 1, "deviation"):
        doc = _good()
        if where == "deviation":
            base = {"position_mm": [1.0, 2.0, 3.0]}
            old = doc["deviation"]
        else:
            assert isinstance(where, int)
            base = {"index": where}
            old = doc["poses"][where]
        new = {**base, **change} if _READING_KEYS & set(change) else {**old, **change}
        if where == "deviation":
            doc["deviation"] = new
        else:
            doc["poses"][where] = new
        _check(_raw(doc))


@pytest.mark.parametrize(
    "raw",
    [
        b"",
        b"{'seq': 0",
        b'{"seq":0,"poses":[{"index":0,"points_mm":[[1,2,NaN]],"labels":[true]}]}',
        b'{"seq":0,"poses":[{"index":0,"points_mm":[[1,2,Infinity]],"labels":[true]}]}',
        b'{"seq":0,"poses":[{"index":0,"points_mm":[[1,2,1e400]],"labels":[true]}]}',
        b'{"seq":0,"seq":1}',
        b'{"s\\u0065q":4}',
        b'{"seq":0,"poses":[{"index":0,"points_mm":[[1,2,3]],"labels":[true]}],"x":"true"}',
        b'  {"seq":0}  ',
        b'\xef\xbb\xbf{"seq":0}',
        b'{"seq":0,"poses":[{"index":0,"points_mm":[[1,2,3]],"labels":[tru]}]}',
        b'{"seq":123456789012345678901234567890}',
    ],
)
def test_fast_path_agrees_with_the_model_on_raw_bodies(raw: bytes) -> None:
    _check(raw)


_number = st.one_of(
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=False, allow_infinity=False),
    st.booleans(),
    st.none(),
    st.text(max_size=3),
)
_row = st.lists(_number, min_size=2, max_size=4)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    points=st.lists(st.one_of(_row, _number), max_size=6),
    labels=st.one_of(st.none(), st.lists(st.one_of(st.booleans(), _number), max_size=6)),
    ids=st.one_of(st.none(), st.lists(_number, max_size=4)),
    probabilities=st.one_of(st.none(), st.lists(_number, max_size=6)),
    seq=_number,
)
def test_fast_path_never_accepts_what_the_model_refuses(
    points: list[Any], labels: Any, ids: Any, probabilities: Any, seq: Any
) -> None:
    pose: dict[str, Any] = {"index": 0, "points_mm": points}
    for key, value in (("labels", labels), ("lattice_ids", ids), ("probabilities", probabilities)):
        if value is not None:
            pose[key] = value
    doc = {"seq": seq if not isinstance(seq, float) or math.isfinite(seq) else 0, "poses": [pose]}
    _check(json.dumps(doc).encode())


# ----------------------------------------------------------------------------- snapping


@pytest.fixture(scope="module")
def tiny() -> Any:
    scenario, config = tiny_scenario(0), tiny_config()
    return scenario, build_world(scenario, config)


def _reference_snap(scenario: Any, world: Any, r: ReadingArrays, where: str) -> Any:
    """The pose-by-pose snapping the session did before (its record, or the field of
    its first refused point)."""
    pts, tol = r.points_mm, Limits().snap_tolerance_mm
    a = scenario.anatomy
    outside = np.flatnonzero(np.any((pts < a.box_min_mm) | (pts > a.box_max_mm), axis=1))
    if len(outside):
        return f"{where}.points_mm.{int(outside[0])}"
    lat = world.lattice
    cell = np.rint((pts - lat.origin_mm) / lat.spacing_mm).astype(np.int64)
    off = np.linalg.norm(pts - (lat.origin_mm + cell * lat.spacing_mm), axis=1)
    far = np.flatnonzero(off > tol)
    if len(far):
        return f"{where}.points_mm.{int(far[0])}"
    inside = np.all((cell >= 0) & (cell < np.array(lat.ids.shape)), axis=1)
    ids = np.full(len(pts), -1, dtype=np.int64)
    c = cell[inside]
    ids[inside] = lat.ids[c[:, 0], c[:, 1], c[:, 2]]
    keep = ids >= 0
    assert r.values is not None
    ids, labels = ids[keep], r.values[keep]
    ids, first = np.unique(ids, return_index=True)
    if r.soft:
        entry = {"ids": ids.tolist(), "p": [float(x) for x in labels[first]]}
    else:
        entry = {
            "ids": ids.tolist(),
            "labels": "".join("1" if b else "0" for b in labels[first] > 0.5),
        }
    return entry, int((~keep).sum())


def _one_by_one(scenario: Any, world: Any, readings: list[ReadingArrays]) -> list[Any]:
    out = []
    for k, r in enumerate(readings):
        got = _reference_snap(scenario, world, r, f"poses.{k}")
        out.append(got)
        if isinstance(got, str):
            break
    return out


def test_snapping_all_poses_at_once_equals_pose_by_pose(tiny: Any) -> None:
    scenario, world = tiny
    rng = np.random.default_rng(4)
    pts = world.query_points_mm
    lo, hi = scenario.anatomy.box_min_mm, scenario.anatomy.box_max_mm
    for trial in range(40):
        readings = []
        for _ in range(int(rng.integers(1, 5))):
            n = int(rng.integers(0, 30))
            chosen = pts[rng.integers(len(pts), size=n)] + rng.normal(0, 0.05, (n, 3))
            if trial % 4 == 1 and n:
                chosen[rng.integers(n)] = hi + 5.0  # outside the box
            if trial % 4 == 2 and n:
                chosen[rng.integers(n)] += 1.3  # off the lattice
            if trial % 4 == 3 and n:  # inside the box, outside the mapped tissue
                chosen[rng.integers(n)] = lo + 0.0
            values = rng.random(n)
            soft = bool(rng.integers(2))
            readings.append(
                ReadingArrays(chosen, None, values if soft else (values > 0.5) * 1.0, soft)
            )
        snapper = Snapper(scenario, world, Limits().snap_tolerance_mm, readings)
        together: list[Any] = []
        for k in range(len(readings)):
            try:
                entry, decoded, ignored = snapper.entry(k, f"poses.{k}")
            except SnapError as exc:
                together.append(exc.field)
                break
            together.append((entry, ignored))
            ids, values = decoded
            assert ids.tolist() == entry["ids"]
            if "p" in entry:
                assert values.tolist() == entry["p"]
            else:
                assert "".join("1" if v else "0" for v in values) == entry["labels"]
        assert together == _one_by_one(scenario, world, readings)


def test_a_bad_start_reading_is_a_422_naming_the_field(tiny: Any) -> None:
    from anatomap.planner.errors import ConfigError

    scenario, world = tiny
    bad = Reading.model_validate(
        {"points_mm": [(scenario.anatomy.box_max_mm + 3.0).tolist()], "labels": [True]}
    )
    with pytest.raises(ConfigError, match=r"^start_reading\.points_mm\.0: point .* outside"):
        snap_reading(scenario, world, Limits(), bad, "start_reading")


def test_the_fast_path_takes_well_formed_bodies() -> None:
    """It is a fast path: well-formed bodies (points, lattice ids, probabilities, a
    deviation, simulate) do not fall back to the model."""
    for doc in (_good(), {"seq": 0, "simulate": True}, {"seq": 1, "segment": None}):
        assert _fast(_raw(doc)) is not None, doc


def test_the_session_process_lock_is_first_come_first_served() -> None:
    """Threads waiting on one session process get it in the order they asked."""
    import threading
    import time

    from anatomap.service.sessions_host import _FifoLock

    lock, order = _FifoLock(), []
    lock.__enter__()
    threads = []
    for k in range(8):
        t = threading.Thread(
            target=lambda k=k: (lock.__enter__(), order.append(k), lock.__exit__())
        )
        t.start()
        threads.append(t)
        time.sleep(0.02)  # each is waiting before the next asks
    lock.__exit__()
    for t in threads:
        t.join(5)
    assert order == list(range(8))
