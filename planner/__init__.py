"""anatomap planner: scenario model, Bayesian Hilbert map, expected improvement, search.

The planner is the numpy/scipy core of anatomap. It knows nothing about NIfTI files or
HTTP; it reads and writes only its own scenario format (:mod:`anatomap.planner.scenario`).
"""

__version__ = "0.1.0"
