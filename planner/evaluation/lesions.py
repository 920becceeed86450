"""Per-lesion summaries: did the map find each tumor, when, and where.

A trial record's ``lesions`` (see :attr:`~anatomap.planner.episode.loop.EpisodeResult.lesions`)
lists, per scenario tumor at the stop, whether the map found it (occupancy > 0.5 on at
least half of its points), the arc length at which it was first found, its localisation
error (occupancy-weighted centroid within 20 mm against the true centroid, mm) and, with
a CT prior, whether the CT showed it. :func:`lesion_summary` pools them per method.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

__all__ = ["SMALL_MM", "lesion_summary", "wilson_interval"]

#: Lesions at least this large (equivalent diameter, mm) are the "≥ 8 mm" class.
SMALL_MM = 8.0


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score 95 % interval of a rate k / n (NaN, NaN when n = 0)."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def _rate(lesions: Sequence[dict[str, Any]]) -> dict[str, Any]:
    n = len(lesions)
    k = sum(bool(x["found"]) for x in lesions)
    lo, hi = wilson_interval(k, n)
    return {"n": n, "found": k, "rate": k / n if n else math.nan, "ci_low": lo, "ci_high": hi}


def _median(values: Iterable[float | None]) -> float:
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return float(np.median(v)) if v else math.nan


def lesion_summary(trials: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Pooled per-lesion figures of one method's trials::

        {"all", "ge_8mm", "lt_8mm", "prior_missed", "prior_missed_ge_8mm", "prior_shown":
             {"n", "found", "rate", "ci_low", "ci_high"},     # Wilson 95 % interval
         "found_arc_mm_median", "found_arc_mm_mean",         # over found lesions
         "localisation_error_mm_median", "localisation_error_mm_p90"}   # found lesions

    The ``prior_*`` classes are empty (n = 0) without a prior.
    """
    lesions = [x for t in trials for x in t.get("lesions") or []]
    big = [x for x in lesions if x["diameter_mm"] >= SMALL_MM]
    small = [x for x in lesions if x["diameter_mm"] < SMALL_MM]
    missed = [x for x in lesions if x.get("prior_shown") is False]
    shown = [x for x in lesions if x.get("prior_shown") is True]
    found = [x for x in lesions if x["found"]]
    arcs = [float(x["found_arc_mm"]) for x in found if x.get("found_arc_mm") is not None]
    errs = [
        float(x["localisation_error_mm"])
        for x in found
        if x.get("localisation_error_mm") is not None
        and math.isfinite(float(x["localisation_error_mm"]))
    ]
    return {
        "all": _rate(lesions),
        "ge_8mm": _rate(big),
        "lt_8mm": _rate(small),
        "prior_shown": _rate(shown),
        "prior_missed": _rate(missed),
        "prior_missed_ge_8mm": _rate([x for x in missed if x["diameter_mm"] >= SMALL_MM]),
        "found_arc_mm_median": _median(arcs),
        "found_arc_mm_mean": float(np.mean(arcs)) if arcs else math.nan,
        "localisation_error_mm_median": _median(errs),
        "localisation_error_mm_p90": float(np.percentile(errs, 90)) if errs else math.nan,
    }
