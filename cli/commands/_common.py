"""Helpers shared by CLI commands: episode config from flags, executors."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.errors import ConfigError


def add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        metavar="FILE",
        help="JSON file with episode settings: {sensor, map, planner, stop} sections",
    )
    p.add_argument(
        "--set",
        metavar="SECTION.KEY=VALUE",
        action="append",
        default=[],
        help="override one setting, e.g. --set planner.lam=500 (repeatable)",
    )
    p.add_argument("--stop", choices=["oracle", "map"], help="stop rule (default: oracle)")


def config_from_args(args: argparse.Namespace) -> EpisodeConfig:
    data: dict[str, Any] = {}
    if getattr(args, "config", None):
        path = Path(args.config)
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read config ({exc.strerror})") from exc
        except ValueError as exc:
            raise ConfigError(f"{path}: not valid JSON ({exc})") from exc
    for item in getattr(args, "set", []) or []:
        key, sep, raw = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot:
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        try:
            value = json.loads(raw)
        except ValueError:
            value = raw
        data.setdefault(section, {})[name] = value
    if getattr(args, "stop", None):
        data.setdefault("stop", {})["rule"] = args.stop
    return EpisodeConfig.from_dict(data)
