"""anatomap service: the FastAPI app, job store, workers, SSE, MCAP logs and the CLI.

This package is the composition root: it imports ``planner`` and ``pipeline``.
"""
