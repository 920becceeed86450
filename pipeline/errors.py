"""The pipeline's exception types.

Every error names the file it is about and says what is wrong with it, so a user can
fix the input (or pass the option that accepts it) without reading the code.
"""

from __future__ import annotations

from anatomap.planner.errors import AnatomapError

__all__ = ["InputError"]


class InputError(AnatomapError, ValueError):
    """An input file (or a pair of them) cannot be turned into a scenario.

    The message starts with the offending path.
    """
