"""The project's own exception types.

Every error a user can cause derives from :class:`AnatomapError`; the service maps these
to HTTP status codes in one place (``anatomap.service.errors``).
"""

from __future__ import annotations

__all__ = ["AnatomapError", "ConfigError", "ScenarioError", "ScenarioNotFound"]


class AnatomapError(Exception):
    """Base class for errors anatomap raises on bad input."""


class ConfigError(AnatomapError, ValueError):
    """A planner, sensor or evaluation parameter is invalid (names the field)."""


class ScenarioError(AnatomapError, ValueError):
    """A scenario is malformed or its files are missing or corrupt (names the file)."""


class ScenarioNotFound(AnatomapError, LookupError):
    """No scenario with the requested id exists in the store."""
