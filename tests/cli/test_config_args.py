"""``--config FILE`` and ``--set PATH=VALUE`` go through the episode config schema."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from anatomap.cli.commands._common import add_config_args, config_from_args, parse_set
from anatomap.planner.config import EpisodeConfig
from anatomap.planner.errors import ConfigError


def _config(*argv: str) -> EpisodeConfig:
    parser = argparse.ArgumentParser()
    add_config_args(parser)
    return config_from_args(parser.parse_args(list(argv)))


def _sets(*items: str) -> EpisodeConfig:
    return _config(*[a for item in items for a in ("--set", item)])


def _get(config: EpisodeConfig, path: str) -> object:
    value: object = config
    for part in path.split("."):
        value = getattr(value, part)
    return value


@pytest.mark.parametrize(
    ("item", "expected"),
    [
        ("map.repeat_observations=False", False),
        ("map.repeat_observations=false", False),
        ("map.repeat_observations=TRUE", True),
        ("planner.lam=500", 500.0),
        ("planner.lam=1e3", 1000.0),
        ("planner.lam=0", 0.0),
        ("stop.max_iterations=1e3", 1000),
        ("stop.max_iterations=12", 12),
        ("map.hinges=[9,9,6]", (9, 9, 6)),
        ("map.hinges=9,9,6", (9, 9, 6)),
        ("map.hinges= 9, 9, 6", (9, 9, 6)),
        ("map.update=diagonal", "diagonal"),
        ('map.update="diagonal"', "diagonal"),
        ("stop.rule=map", "map"),
        ("methods.gain_rate.replan_mm=20", 20.0),
        ("methods.gain_lookahead.first_k=4", 4),
        ("methods.gain_rate.path_cost=ei", "ei"),
        ("methods.boustrophedon.replan_mm=25", 25.0),
        ("methods.boustrophedon.replan_mm=null", None),
    ],
)
def test_set_parses_by_the_field_type(item: str, expected: object) -> None:
    config = _sets(item)
    value = _get(config, item.partition("=")[0])
    assert value == expected and type(value) is type(expected), (item, value)


def test_set_changes_only_its_field_and_applies_in_order() -> None:
    config = _sets("methods.gain_rate.replan_mm=20", "planner.lam=1", "planner.lam=2")
    defaults = EpisodeConfig()
    assert config.methods.gain_rate.replan_mm == 20.0 and config.planner.lam == 2.0
    assert config.methods.gain_rate.offset_mm == defaults.methods.gain_rate.offset_mm
    assert config.methods.gain_hideable == defaults.methods.gain_hideable
    assert config.map == defaults.map


@pytest.mark.parametrize(
    ("item", "words"),
    [
        # bad values name the field
        ("map.repeat_observations=yes", "map.repeat_observations: Input should be a valid boolean"),
        ("map.repeat_observations=1", "map.repeat_observations: Input should be a valid boolean"),
        ("planner.lam=true", "planner.lam: Input should be a valid number"),
        ("planner.lam=abc", "planner.lam: Input should be a valid number (got 'abc')"),
        ("planner.lam=NaN", "planner.lam: Input should be a finite number"),
        ("planner.lam=-1", "planner.lam: Input should be greater than or equal to 0"),
        ("stop.max_iterations=2.5", "stop.max_iterations: Input should be a valid integer"),
        ("stop.max_iterations=5001", "stop.max_iterations: Input should be less than or equal"),
        ("map.hinges=500,9,6", "map.hinges.0: Input should be less than or equal to 64"),
        ("map.hinges=[9,9]", "map.hinges.2: Field required"),
        ("map.hinges=64,64,64", "262144 hinges"),
        ("map.update=fast", "map.update: Input should be 'coupled' or 'diagonal'"),
        ("methods.gain_rate.replan_mm=null", "methods.gain_rate.replan_mm: Input should be"),
        ("methods.gain_rate.replan_mm=0", "methods.gain_rate.replan_mm: Input should be greater"),
        # unknown paths name them and list what is allowed
        ("mapp.hinges=9,9,6", "unknown config section 'mapp'; allowed: sensor, map, planner"),
        ("lam=1", "unknown config section 'lam'"),
        ("map.hinge=9,9,6", "unknown key 'hinge' in map; allowed: hinges, hinge_layout"),
        ("methods.gain_rat.replan_mm=1", "unknown key 'gain_rat' in methods; allowed: oracle"),
        ("methods.gain_rate.replan=1", "unknown key 'replan' in methods.gain_rate; allowed: repl"),
        ("methods.gain_rate=1", "methods.gain_rate is a section; set one of its keys: replan_mm"),
        ("map.hinges.x=1", "map.hinges is a value, not a section"),
        ("planner.lam", "expected PATH=VALUE"),
        ("=1", "expected PATH=VALUE"),
    ],
)
def test_set_errors_name_the_field(item: str, words: str) -> None:
    with pytest.raises(ConfigError) as err:
        _sets(item)
    message = str(err.value)
    assert message.startswith(f"--set {item}: ") and words in message, message


def test_parse_set_returns_the_path() -> None:
    assert parse_set("methods.gain_rate.replan_mm=20") == (
        ["methods", "gain_rate", "replan_mm"],
        20,
    )
    assert parse_set("map.hinges=9,9,6") == (["map", "hinges"], [9, 9, 6])


def test_config_file_validates_with_its_name(tmp_path: Path) -> None:
    good = tmp_path / "good.json"
    good.write_text(
        json.dumps(
            {
                "map": {"hinges": [9, 9, 6], "repeat_observations": False},
                "planner": {"lam": 7000},
                "methods": {"gain_rate": {"replan_mm": 15}},
            }
        )
    )
    config = _config("--config", str(good), "--set", "planner.lam=10", "--stop", "map")
    assert config.map.hinges == (9, 9, 6) and config.map.repeat_observations is False
    assert config.planner.lam == 10.0 and config.stop.rule == "map"
    assert config.methods.gain_rate.replan_mm == 15.0
    # the results.json form round-trips
    full = tmp_path / "full.json"
    full.write_text(json.dumps(config.to_dict()))
    assert _config("--config", str(full)) == config

    for body, words in [
        ({"map": {"repeat_observations": "False"}}, "map.repeat_observations: Input should be"),
        ({"map": {"hinges": [500, 9, 6]}}, "map.hinges.0: Input should be less than or equal"),
        ({"planner": {"lam": True}}, "planner.lam: Input should be a valid number"),
        ({"map": {"nonsense": 1}}, "map.nonsense: unknown key; allowed: hinges"),
        ({"mapp": {}}, "mapp: unknown config section; allowed: sensor"),
        ([1, 2], "config must be an object"),
    ]:
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps(body))
        with pytest.raises(ConfigError) as err:
            _config("--config", str(bad))
        assert str(err.value).startswith(f"{bad}: ") and words in str(err.value), err.value

    nan = tmp_path / "nan.json"
    nan.write_text('{"planner": {"lam": NaN}}')
    with pytest.raises(ConfigError, match=r"nan\.json: planner\.lam: Input should be a finite"):
        _config("--config", str(nan))
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(ConfigError, match=r"broken\.json: not valid JSON"):
        _config("--config", str(broken))
    with pytest.raises(ConfigError, match=r"missing\.json: cannot read config"):
        _config("--config", str(tmp_path / "missing.json"))


def test_no_flags_is_the_default_config() -> None:
    assert _config() == EpisodeConfig()
