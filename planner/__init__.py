"""anatomap planner: the numpy/scipy core — scenarios, sensing, mapping, planning,
episodes and their evaluation.

It knows nothing about NIfTI files or HTTP; it reads and writes only its own scenario
format (:mod:`anatomap.planner.scenario`). Its rooms, each one concept, import
downwards only (checked by import-linter in CI): ``evaluation`` → ``episode`` →
``planning`` → ``stopping`` → ``sensing`` → ``mapping`` → ``scenario`` →
``geometry`` / ``search`` / ``metrics`` → ``config`` → ``errors`` / ``storage`` /
``caching``.
"""

__version__ = "0.1.0"
