"""The planner registry: method names to planner factories, built-in and plugins.

Built-in planners are registered here. Third-party planners register through the
``anatomap.planners`` entry-point group: an entry point's name is the method name and
its object a :data:`~anatomap.planner.planning.base.PlannerFactory` (a callable taking
the :class:`~anatomap.planner.config.EpisodeConfig` and returning a
:class:`~anatomap.planner.planning.base.Planner`; a class whose ``__init__`` takes the
config qualifies). In ``pyproject.toml`` of the plugin's distribution::

    [project.entry-points."anatomap.planners"]
    my-planner = "my_package.planners:MyPlanner"

Then ``anatomap evaluate --methods my-planner`` and REST jobs with
``"method": "my-planner"`` run it. A plugin cannot replace a built-in name (it is
skipped with a warning), and one that fails to load is reported when it is asked for,
not when the registry is listed.
"""

from __future__ import annotations

import functools
import sys
import warnings
from importlib.metadata import EntryPoint, entry_points

from anatomap.planner.config import METHODS, EpisodeConfig
from anatomap.planner.errors import ConfigError
from anatomap.planner.planning.base import Planner, PlannerFactory
from anatomap.planner.planning.coverage import Boustrophedon
from anatomap.planner.planning.informed import GainHideable, GainLookahead, GainRate
from anatomap.planner.planning.lesion import GainLesion
from anatomap.planner.planning.oracle import Oracle
from anatomap.planner.planning.paper import (
    AStarDistance,
    DijkstraEI,
    Ours,
    OursNoReplan,
    StraightLine,
)

__all__ = ["ENTRY_POINT_GROUP", "available_methods", "make_planner", "plugin_entry_points"]

#: The entry-point group third-party planners register in.
ENTRY_POINT_GROUP = "anatomap.planners"

_BUILTIN: dict[str, PlannerFactory] = {
    p.name: p
    for p in (
        Ours,
        OursNoReplan,
        StraightLine,
        AStarDistance,
        DijkstraEI,
        Oracle,
        Boustrophedon,
        GainRate,
        GainLookahead,
        GainHideable,
        GainLesion,
    )
}
assert tuple(_BUILTIN) == METHODS, "METHODS and the built-in registry disagree"


def plugin_entry_points() -> dict[str, EntryPoint]:
    """The installed ``anatomap.planners`` entry points by name (built-in names skipped).

    Scanning the installed distributions reads every one's metadata (milliseconds, and
    the service asks on every job request), so the scan is cached per ``sys.path``: a
    process sees the plugins installed when it first asked (a new install needs a new
    process, as for any Python import) or under a changed path.
    """
    return dict(_scan_plugins(tuple(sys.path)))


@functools.lru_cache(maxsize=4)
def _scan_plugins(path: tuple[str, ...]) -> tuple[tuple[str, EntryPoint], ...]:
    found: dict[str, EntryPoint] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in _BUILTIN:
            warnings.warn(
                f"planner plugin {ep.value!r} ignored: {ep.name!r} is a built-in method",
                RuntimeWarning,
                stacklevel=2,
            )
            continue
        found.setdefault(ep.name, ep)
    return tuple(found.items())


def available_methods() -> tuple[str, ...]:
    """Every method name that :func:`make_planner` accepts: built-ins, then plugins."""
    return METHODS + tuple(sorted(plugin_entry_points()))


def make_planner(name: str, config: EpisodeConfig | None = None) -> Planner:
    """A new planner for one episode of ``name`` under ``config`` (default settings)."""
    config = config or EpisodeConfig()
    factory = _BUILTIN.get(name)
    if factory is None:
        ep = plugin_entry_points().get(name)
        if ep is None:
            choices = ", ".join(available_methods())
            raise ConfigError(f"unknown method {name!r}; choose from {choices}")
        try:
            factory = ep.load()
        except Exception as exc:
            raise ConfigError(
                f"planner plugin {name!r} ({ep.value}) failed to load: {exc}"
            ) from exc
    planner = factory(config)
    if not isinstance(planner, Planner):
        raise ConfigError(
            f"planner {name!r} does not implement the Planner protocol "
            "(needs name, replan_mm and next_path(ctx, current))"
        )
    return planner
