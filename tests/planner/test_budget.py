"""The work estimate: pure, finite (or inf) for any config, and it names the field."""

from __future__ import annotations

import math

import pytest

from anatomap.planner.budget import (
    ScenarioSize,
    WorkLimitExceeded,
    WorkLimits,
    check_work,
    estimate_work,
)
from anatomap.planner.config import EpisodeConfig

LITS = ScenarioSize(n_vertices=3600, box_mm=(220.0, 180.0, 170.0), n_eval_points=60_000)
TINY = ScenarioSize(n_vertices=625, box_mm=(100.0, 71.3, 100.0), n_eval_points=18_730)


@pytest.mark.parametrize("method", ["ours", "gain-rate", "gain-lookahead", "boustrophedon"])
@pytest.mark.parametrize("size", [LITS, TINY])
def test_defaults_fit_with_room(method: str, size: ScenarioSize) -> None:
    est = check_work(EpisodeConfig(), size, WorkLimits(), method)
    assert est.peak_bytes < WorkLimits().max_bytes / 2
    assert est.total_ops < WorkLimits().max_ops / 5


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"sensor": {"depth_mm": 200.0, "half_angle_deg": 80.0}}, "sensor.half_angle_deg"),
        ({"map": {"length_scale_factor": 10.0, "truncate": 5.0}}, "map.truncate"),
        ({"map": {"lattice_mm": 1.0}}, "map.lattice_mm"),
        ({"planner": {"step_mm": 0.1, "replan_mm": 50000.0}}, "planner.step_mm"),
        ({"stop": {"min_tumor_radius_mm": 50.0}}, "stop.min_tumor_radius_mm"),
        ({"map": {"hinges": [40, 40, 12], "length_scale_factor": 2.0}}, "map.hinges"),
    ],
)
def test_each_scaling_field_is_bounded(changes: dict, field: str) -> None:
    config = EpisodeConfig().replace(**changes)
    with pytest.raises(WorkLimitExceeded) as info:
        check_work(config, LITS, WorkLimits(), names={"max_bytes": "ENV_BYTES"})
    assert info.value.field == field
    assert str(info.value).startswith(field)


def test_the_product_is_bounded_when_each_field_is_not() -> None:
    # Every field is individually acceptable; the iterations multiply the per-step work.
    base = EpisodeConfig().replace(map={"lattice_mm": 2.0}, stop={"min_tumor_radius_mm": 14.0})
    check_work(base.replace(stop={"max_iterations": 50}), TINY, WorkLimits())
    with pytest.raises(WorkLimitExceeded, match="estimated work"):
        check_work(base.replace(stop={"max_iterations": 5000}), TINY, WorkLimits())


def test_estimate_saturates_instead_of_overflowing() -> None:
    extreme = EpisodeConfig().replace(
        sensor={"depth_mm": 200.0, "half_angle_deg": 89.999999},
        map={"hinges": [64, 64, 8], "length_scale_factor": 10.0, "truncate": 5.0},
        planner={"step_mm": 0.1, "replan_mm": 100000.0, "lam": 1e12},
        stop={"max_iterations": 5000, "max_length_mm": 100000.0, "min_tumor_radius_mm": 50.0},
    )
    huge = ScenarioSize(n_vertices=10**7, box_mm=(1e300, 1e300, 1e300), n_eval_points=10**12)
    est = estimate_work(extreme, huge, "gain-lookahead")
    assert not math.isnan(est.peak_bytes) and not math.isnan(est.total_ops)
    with pytest.raises(WorkLimitExceeded):
        check_work(extreme, huge, WorkLimits())
