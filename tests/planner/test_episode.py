import numpy as np
import pytest

from anatomap.planner.config import METHODS, EpisodeConfig
from anatomap.planner.episode import EpisodeCancelled, run_episode, start_vertex_for
from anatomap.planner.errors import ConfigError
from anatomap.planner.testing import tiny_config, tiny_scenario


@pytest.fixture(scope="module")
def scn():
    return tiny_scenario()


def _strip(d):
    d = dict(d)
    d.pop("timings")
    d["records"] = [{k: v for k, v in r.items() if not k.endswith("_ms")} for r in d["records"]]
    return d


@pytest.mark.parametrize("method", METHODS)
def test_every_method_reaches_the_target(scn, method):
    res = run_episode(scn, method, config=tiny_config(), seed=3)
    assert res.reached, res.stop_reason
    assert res.detection_fraction >= 0.95
    assert res.arc_length_mm <= res.total_length_mm + 1e-9
    assert res.path[0] == res.start_vertex
    # Path length equals the sum of the executed straight segments.
    pos = np.asarray(res.path_positions_mm)
    assert np.linalg.norm(np.diff(pos, axis=0), axis=1).sum() == pytest.approx(res.total_length_mm)
    assert 0 <= res.auprc <= 1


def test_same_seed_same_result(scn):
    a = run_episode(scn, "ours", config=tiny_config(), seed=11).to_dict()
    b = run_episode(scn, "ours", config=tiny_config(), seed=11).to_dict()
    assert _strip(a) == _strip(b)
    assert a["start_vertex"] == start_vertex_for(scn, 11)


def test_replanning_segments_respect_threshold(scn):
    cfg = tiny_config(planner={"replan_mm": 30.0})
    res = run_episode(scn, "astar-distance", config=cfg, seed=5)
    pos = scn.workspace.positions_mm
    for rec in res.records[:-1]:
        seg = pos[rec.segment]
        length = np.linalg.norm(np.diff(seg, axis=0), axis=1).sum()
        # A segment stops at the first vertex past the threshold, or at its goal.
        longest = scn.workspace.edge_lengths_mm.max()
        assert length < 30.0 + longest + 1e-9 or rec.segment[-1] == rec.goal_vertex


def test_budget_exhaustion_is_reported_not_hidden(scn):
    cfg = tiny_config(stop={"max_length_mm": 20.0})
    res = run_episode(scn, "astar-distance", config=cfg, seed=2)
    assert not res.reached
    assert res.stop_reason == "length_budget"


def test_repeated_observations_weight_the_map(scn):
    # The paper feeds every sensing step's data to the map: the same point seen twice
    # counts twice. Without repeats the episode still runs and observes the same points.
    a = run_episode(scn, "astar-distance", config=tiny_config(), seed=4)
    b = run_episode(
        scn, "astar-distance", config=tiny_config(map={"repeat_observations": False}), seed=4
    )
    assert a.records[0].new_points > 0 and b.records[0].new_points > 0
    assert a.records[0].new_points >= b.records[0].new_points


def test_cancellation(scn):
    with pytest.raises(EpisodeCancelled):
        run_episode(scn, "ours", config=tiny_config(), should_cancel=lambda: True)


def test_on_iteration_sees_every_iteration(scn):
    seen = []
    res = run_episode(scn, "ours", config=tiny_config(), seed=1, on_iteration=seen.append)
    assert [v.record.iteration for v in seen] == list(range(1, res.iterations + 1))
    assert seen[-1].occupancy.shape == seen[-1].ei.shape == (len(seen[-1].query_points_mm),)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"planner": {"lam": -1}}, "planner.lam"),
        ({"planner": {"lamda": 1}}, "unknown key"),
        ({"plan": {}}, "unknown config section"),
        ({"map": {"update": "fast"}}, "map.update"),
        ({"map": {"hinges": [1, 2, 3]}}, "map.hinges"),
        ({"stop": {"detection_target": 1.5}}, "stop.detection_target"),
        ({"stop": {"rule": "maybe"}}, "stop.rule"),
        ({"sensor": {"half_angle_deg": 100}}, "sensor.half_angle_deg"),
    ],
)
def test_invalid_configuration_raises_clear_error(data, match):
    with pytest.raises(ConfigError, match=match):
        EpisodeConfig.from_dict(data)


def test_invalid_method_and_start(scn):
    with pytest.raises(ConfigError, match="unknown method"):
        run_episode(scn, "greedy", config=tiny_config())
    with pytest.raises(ConfigError, match="start_vertex"):
        run_episode(scn, "ours", config=tiny_config(), start_vertex=10**6)
