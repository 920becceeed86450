"""Planners as plugins: the protocol, the truth-free context, the oracle's own channel,
and a third-party planner discovered through the ``anatomap.planners`` entry points."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import sparse

from anatomap.planner.config import METHODS
from anatomap.planner.episode import Episode
from anatomap.planner.errors import ConfigError
from anatomap.planner.planning import Planner, make_planner
from anatomap.planner.planning.registry import available_methods
from anatomap.planner.scenario import LabelVolume, Scenario, Tumor
from anatomap.planner.sensing.world import World
from anatomap.planner.testing import (
    EXAMPLE_PLUGIN_METHOD as PLUGIN_METHOD,
)
from anatomap.planner.testing import (
    install_example_plugin,
    tiny_config,
    tiny_scenario,
)


def _reachable_objects(root: object) -> list[object]:
    """Every object reachable from ``root`` through attributes, containers and arrays'
    bases (a crude object-graph walk)."""
    seen: dict[int, object] = {}
    stack = [root]
    while stack:
        obj = stack.pop()
        if id(obj) in seen or isinstance(obj, str | bytes | int | float | bool | type(None)):
            continue
        seen[id(obj)] = obj
        if isinstance(obj, dict):
            stack += list(obj.values())
        elif isinstance(obj, list | tuple | set | frozenset):
            stack += list(obj)
        elif isinstance(obj, np.ndarray):
            if obj.base is not None:
                stack.append(obj.base)
        elif sparse.issparse(obj):
            continue
        else:
            stack += list(getattr(obj, "__dict__", {}).values())
    return list(seen.values())


def _episode_after(method: str, steps: int, scenario: Scenario | None = None) -> Episode:
    scn = scenario or tiny_scenario()
    cfg = tiny_config()
    ep = Episode(World(scn, cfg), cfg, make_planner(method, cfg), 3)
    ep.sense_start()
    for _ in range(steps):
        if ep.done:
            break
        ep.step()
    ep.update_map()
    ep.evaluate_ei()
    return ep


def test_plan_context_carries_no_ground_truth():
    ep = _episode_after("ours", 2)
    ctx = ep.context()
    reach = _reachable_objects(ctx)
    forbidden = (Scenario, LabelVolume, Tumor, World)
    assert not [type(o).__name__ for o in reach if isinstance(o, forbidden)]
    labels = ep.world.query_labels
    tumors = ep.world.tumor_points_mm
    arrays = [o for o in reach if isinstance(o, np.ndarray)]
    assert not any(a is labels or a is tumors for a in arrays)
    assert not hasattr(ctx, "detected") and not hasattr(ctx.geometry, "tumor_points_mm")


@pytest.mark.parametrize("method", [m for m in METHODS if m != "oracle"])
def test_non_oracle_planner_ignores_the_truth(method):
    """Same map state, same workspace, another tumor layout behind it: the same path."""
    a, b = tiny_scenario(layout=0), tiny_scenario(layout=1)
    assert not np.array_equal(a.truth.labels, b.truth.labels)
    np.testing.assert_array_equal(a.workspace.positions_mm, b.workspace.positions_mm)
    ep = _episode_after("ours", 2, a)
    world_b = World(b, ep.config)
    assert not np.array_equal(ep.world.query_labels, world_b.query_labels)
    ctx_a = ep.context()
    ctx_b = dataclasses.replace(ctx_a, geometry=world_b.geometry)
    got_a = make_planner(method, ep.config).next_path(ctx_a, ep.current)
    got_b = make_planner(method, ep.config).next_path(ctx_b, ep.current)
    assert got_a == got_b
    assert len(got_a[0]) >= 2, "the planner should have somewhere to go"


def test_oracle_reads_the_truth_only_through_its_channel():
    cfg = tiny_config()
    oracle = make_planner("oracle", cfg)
    ep = _episode_after("ours", 1)
    with pytest.raises(RuntimeError, match="bind_truth"):
        oracle.next_path(ep.context(), ep.current)
    truth = ep.ground_truth()
    assert not truth.detected.flags.writeable
    oracle.bind_truth(truth)  # type: ignore[attr-defined]
    path, goal = oracle.next_path(ep.context(), ep.current)
    assert path[0] == ep.current and goal == path[-1] and len(path) >= 2


def test_every_builtin_implements_the_protocol_with_config_tunables():
    cfg = tiny_config().replace(
        methods={"gain_rate": {"replan_mm": 25.0}, "boustrophedon": {"replan_mm": 40.0}}
    )
    for m in METHODS:
        p = make_planner(m, cfg)
        assert isinstance(p, Planner) and p.name == m
    assert make_planner("gain-rate", cfg).replan_mm == 25.0
    assert make_planner("boustrophedon", cfg).replan_mm == 40.0
    assert make_planner("ours", cfg.replace(planner={"replan_mm": 45.0})).replan_mm == 45.0
    assert make_planner("ours-noreplan", cfg).replan_mm is None
    assert make_planner("gain-hideable", cfg).replan_mm == 20.0


def test_unknown_method_names_the_choices():
    with pytest.raises(ConfigError, match=r"unknown method .nope.; choose from ours"):
        make_planner("nope")


# --------------------------------------------------------------------------- plugins


def _run(code: str, site: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(site)}
    return subprocess.run(
        [sys.executable, "-c", code, *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )


def test_a_plugin_distribution_runs_through_evaluate(tmp_path):
    site = tmp_path / "site"
    install_example_plugin(site)
    assert PLUGIN_METHOD not in available_methods()  # not on this process's path
    listed = _run(
        "from anatomap.planner.planning.registry import available_methods;"
        "print(','.join(available_methods()))",
        site,
    )
    assert listed.returncode == 0, listed.stderr
    assert PLUGIN_METHOD in listed.stdout.strip().split(",")
    out = tmp_path / "eval"
    cli = "import sys; from anatomap.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = _run(
        cli,
        site,
        "evaluate",
        "--synthetic",
        "--layouts",
        "1",
        "--starts",
        "1",
        "--methods",
        f"ours,{PLUGIN_METHOD}",
        "--out",
        str(out),
        "--workers",
        "1",
        "--no-figures",
        "--no-progress",
        "--set",
        "map.hinges=[9,9,6]",
        "--set",
        "stop.max_iterations=60",
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((out / "results.json").read_text())
    trials = [t for t in doc["trials"] if t["method"] == PLUGIN_METHOD]
    assert len(trials) == 1 and trials[0]["iterations"] > 0
    assert trials[0]["detection_fraction"] > 0 and trials[0]["total_length_mm"] > 0
    assert PLUGIN_METHOD in (out / "summary.md").read_text()
