"""Planners: the :class:`Planner` protocol and its context, the paper's method and
baselines, the oracle, the planners beyond the paper, and the registry.

- :mod:`.base` — :class:`PlanContext`, the goal rule, edge integrals, shared helpers;
- :mod:`.paper` — ``ours``, ``ours-noreplan``, ``straight-line``, ``astar-distance``,
  ``dijkstra-ei``;
- :mod:`.oracle` — ``oracle`` (knows the tumors, through its own channel);
- :mod:`.informed` — ``gain-rate``, ``gain-lookahead``, ``gain-hideable``;
- :mod:`.lesion` — ``gain-lesion`` (``gain-lookahead`` that trusts the tumor readings
  and floors the value of unsensed tissue at the base rate);
- :mod:`.coverage` — ``boustrophedon``;
- :mod:`.registry` — names to planners, built-in and third-party (entry points).
"""

from anatomap.planner.planning.base import PlanContext, Planner
from anatomap.planner.planning.registry import make_planner

__all__ = ["PlanContext", "Planner", "make_planner"]
