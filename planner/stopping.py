"""Stopping rules and their measures: when an episode ends.

- ``oracle`` (the paper's evaluation stop): ``stop.detection_target`` of the reachable
  tumor points have been inside a sensed cone (needs ground truth);
- ``map`` (no ground truth): the map says little is left to find — the expected tumor
  volume still unobserved (:func:`map_stop_measures`), the best single cone's, and
  optionally the *hideable* volume (:func:`hideable_points`), each against its prior
  value (:func:`prior_stop_measures`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage, sparse

from anatomap.planner.geometry.cone import lattice_ball
from anatomap.planner.mapping.information import unobserved_weights
from anatomap.planner.sensing.world import SensingGeometry

__all__ = ["dilate_points", "hideable_points", "map_stop_measures", "prior_stop_measures"]


def map_stop_measures(
    incidence: sparse.csr_matrix,
    occupancy: NDArray[np.floating],
    observed: NDArray[np.bool_],
    point_volume_mm3: float,
) -> tuple[float, float]:
    """What the map says is left to find (inputs as :func:`expected_new_volume`).

    Returns
    -------
    residual_mm3 : float — expected tumor volume still unobserved on the whole lattice,
        ``Σ_{q unobserved} v_q μ(q)``.
    best_cone_mm3 : float — the largest expected newly observed volume of one cone,
        ``max_V G(V)`` (0 for an empty workspace).
    """
    w = unobserved_weights(occupancy, observed, point_volume_mm3)
    gain = np.asarray(incidence @ w).ravel()
    return float(w.sum()), float(gain.max()) if len(gain) else 0.0


def hideable_points(
    world: SensingGeometry, observed: NDArray[np.bool_], radius_mm: float
) -> NDArray[np.bool_]:
    """Unobserved query points that could belong to a tumor no cone has touched yet.

    An untouched tumor lies wholly in unobserved tissue, and one whose semi-axes are all
    at least ``radius_mm`` contains the ball of that radius about its centre. So its
    centre is a point whose ``radius_mm`` ball is all unobserved (the morphological
    erosion of the unobserved set by the ball), and its points lie in the union of those
    balls (the opening). Tissue outside the opening — thin gaps between sensed swaths —
    cannot hide such a tumor, however much of it is unobserved. Lattice cells outside
    the organ or out of every cone's reach count as observed (no reachable tumor there).

    Parameters
    ----------
    world : SensingGeometry — its query lattice (``world.lattice.ids``).
    observed : (Q,) bool — query points already inside a sensed cone.
    radius_mm : float — smallest tumor radius the survey must find (mm, > 0).

    Returns
    -------
    (Q,) bool — the opening, restricted to the query points.
    """
    ball = lattice_ball(radius_mm / world.lattice.spacing_mm)

    def opening(unobserved: NDArray[np.bool_]) -> NDArray[np.bool_]:
        centres = ndimage.binary_erosion(unobserved, structure=ball, border_value=0)
        return np.asarray(ndimage.binary_dilation(centres, structure=ball) & unobserved)

    return np.asarray(world.lattice.filter_points(~np.asarray(observed, dtype=bool), opening))


def dilate_points(
    world: SensingGeometry, points: NDArray[np.bool_], radius_mm: float
) -> NDArray[np.bool_]:
    """Query points within ``radius_mm`` of a marked one (``points``: (Q,) bool), by a
    dilation of the lattice grid with a ball (the same element as :func:`hideable_points`)."""
    ball = lattice_ball(radius_mm / world.lattice.spacing_mm)
    return np.asarray(
        world.lattice.filter_points(
            np.asarray(points, dtype=bool),
            lambda grid: ndimage.binary_dilation(grid, structure=ball),
        )
    )


def prior_stop_measures(
    incidence: sparse.csr_matrix, point_volume_mm3: float
) -> tuple[float, float]:
    """:func:`map_stop_measures` before any sensing (μ = ½ everywhere): the whole
    lattice's and a mean cone's prior expected tumor volume (mm³), both > 0."""
    n, q = incidence.shape
    cone = incidence.nnz / max(1, n)
    return max(0.5 * q * point_volume_mm3, 1e-12), max(0.5 * cone * point_volume_mm3, 1e-12)
