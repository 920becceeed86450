"""The ``anatomap`` command line: the composition root of planner, pipeline and service.

Each subcommand lives in its own module under :mod:`anatomap.cli.commands`.
"""

from anatomap.cli.entrypoint import main

__all__ = ["main"]
