"""Helpers shared by CLI commands: episode config from flags.

``--config FILE`` (JSON, the results.json form) and ``--set PATH=VALUE`` are both checked
against :class:`~anatomap.planner.config.EpisodeConfig`, so they accept exactly what the
REST API and results.json do. ``--set`` walks the dotted path through the schema
(``planner.lam``, ``methods.gain_rate.replan_mm``) and parses VALUE by the field's type:

==================  ==========================================================
field type          VALUE
==================  ==========================================================
bool                ``true`` / ``false`` (any case); anything else is an error
int, float          a JSON number (``20``, ``1e3``; an int field takes ``1e3``)
tuple / list        JSON (``[9,9,6]``) or comma-separated (``9,9,6``)
Literal, str        the raw text (a JSON string literal is unquoted)
Optional            ``null`` for None, else as the type above
==================  ==========================================================

An unknown path is a :class:`ConfigError` naming it and listing the allowed keys; a bad
value one naming the field (``--set map.hinges=500,9,6: map.hinges.0: ...``).
"""

from __future__ import annotations

import argparse
import json
import types
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

from pydantic import BaseModel

from anatomap.planner.config import EpisodeConfig, section_model
from anatomap.planner.errors import ConfigError

__all__ = ["add_config_args", "config_from_args", "parse_set"]


def add_config_args(p: argparse.ArgumentParser) -> None:
    from anatomap.planner.config import PRESETS

    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="start from a named configuration instead of the defaults (paper: the first "
        "version's solver, which reproduces its published numbers); --config and --set "
        "apply on top",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="JSON file with episode settings: {sensor, map, planner, stop, methods, prior} "
        "sections "
        "(as results.json records them; omitted fields keep their defaults)",
    )
    p.add_argument(
        "--set",
        metavar="PATH=VALUE",
        action="append",
        default=[],
        help="override one setting after --config, e.g. --set planner.lam=500, --set "
        "map.hinges=9,9,6, --set map.repeat_observations=false, --set "
        "methods.gain_rate.replan_mm=20 (repeatable)",
    )
    p.add_argument("--stop", choices=["oracle", "map"], help="stop rule (default: oracle)")


def config_from_args(args: argparse.Namespace) -> EpisodeConfig:
    """``--preset``, then ``--config``, then each ``--set`` in order, then ``--stop``; all
    validated."""
    from anatomap.planner.config import preset

    config = preset(args.preset) if getattr(args, "preset", None) else EpisodeConfig()
    if getattr(args, "config", None):
        path = Path(args.config)
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read config ({exc.strerror})") from exc
        except ValueError as exc:
            raise ConfigError(f"{path}: not valid JSON ({exc})") from exc
        try:
            # Omitted fields keep the defaults (or the preset's values).
            config = config.overlay(data)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None
    for item in getattr(args, "set", None) or []:
        keys, value = parse_set(item)
        change: Any = value
        for key in reversed(keys[1:]):
            change = {key: change}
        try:
            config = config.replace(**{keys[0]: change})
        except ConfigError as exc:
            raise ConfigError(f"--set {_short(item)}: {exc}") from None
    if getattr(args, "stop", None):
        config = config.replace(stop={"rule": args.stop})
    return config


def parse_set(item: str) -> tuple[list[str], Any]:
    """``"methods.gain_rate.replan_mm=20"`` → ``(["methods", "gain_rate", "replan_mm"], 20.0)``.

    The value is parsed by the field's type (see the module docstring), not validated:
    bounds and types are checked when the config is built.
    """
    key, sep, raw = item.partition("=")
    keys = key.strip().split(".")
    if not sep or not all(keys):
        raise ConfigError(
            f"--set {_short(item)}: expected PATH=VALUE, e.g. planner.lam=500 or "
            "methods.gain_rate.replan_mm=20"
        )
    model: type[BaseModel] = EpisodeConfig
    for depth, name in enumerate(keys):
        where = ".".join(keys[:depth])
        field = model.model_fields.get(name)
        if field is None:
            what = f"config section {name!r}" if depth == 0 else f"key {name!r} in {where}"
            raise ConfigError(
                f"--set {_short(item)}: unknown {what}; allowed: {', '.join(model.model_fields)}"
            )
        ann = field.annotation
        last = depth == len(keys) - 1
        section = section_model(ann)
        if section is not None:
            if last:
                raise ConfigError(
                    f"--set {_short(item)}: {key.strip()} is a section; set one of its keys: "
                    f"{', '.join(section.model_fields)}"
                )
            model = section
        elif not last:
            path = ".".join(keys[: depth + 1])
            raise ConfigError(f"--set {_short(item)}: {path} is a value, not a section")
    return keys, _parse(ann, raw.strip())


def _unwrap(ann: Any) -> Any:
    while get_origin(ann) is Annotated:
        ann = get_args(ann)[0]
    return ann


def _parse(ann: Any, raw: str) -> Any:
    """VALUE for a field of type ``ann``; what cannot be parsed is passed on as the raw
    string, so that validation names the field and says what it expected."""
    ann = _unwrap(ann)
    origin = get_origin(ann)
    if origin in (Union, types.UnionType):
        options = [a for a in get_args(ann) if a is not type(None)]
        if len(options) < len(get_args(ann)) and raw.lower() == "null":
            return None
        return _parse(options[0], raw) if len(options) == 1 else _json_or_raw(raw)
    if ann is bool:
        lowered = raw.lower()
        return {"true": True, "false": False}.get(lowered, raw)
    if ann is int:
        value = _json_or_raw(raw)
        if isinstance(value, float) and value.is_integer():
            return int(value)
        return value
    if ann is float:
        return _json_or_raw(raw)
    if origin in (tuple, list):
        items = get_args(ann)
        if raw.startswith("["):
            return _json_or_raw(raw)
        parts = [p.strip() for p in raw.split(",")] if raw else []
        if origin is tuple and len(items) == 2 and items[1] is Ellipsis:
            items = (items[0],) * len(parts)
        return [_parse(items[i] if i < len(items) else Any, part) for i, part in enumerate(parts)]
    if origin is Literal or ann is str:
        if len(raw) >= 2 and raw[0] == raw[-1] == '"':
            return _json_or_raw(raw)
        return raw
    return _json_or_raw(raw)


def _json_or_raw(raw: str) -> Any:
    try:
        return json.loads(raw)
    except ValueError:
        return raw


def _short(text: str, limit: int = 80) -> str:
    return text if len(text) <= limit else text[: limit - 1] + "…"
