"""Information measures of the map: expected newly observed tumor volume.

``G(V) = v_q · Σ_{q ∈ cone(V), q unobserved} μ(q)`` with ``μ`` the map's occupancy mean
and ``v_q = lattice_mm³`` the volume a lattice point stands for (mm³). Used by the
information-rate planners (:mod:`anatomap.planner.planning.informed`) and by the map
stop rule (:mod:`anatomap.planner.stopping`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy import sparse

from anatomap.planner.kernels import csr_rows_union

__all__ = [
    "calibrate",
    "cone_union",
    "expected_new_volume",
    "path_new_volume",
    "unobserved_weights",
]


def unobserved_weights(
    occupancy: NDArray[np.floating],
    observed: NDArray[np.bool_],
    point_volume_mm3: float,
    *,
    base_rate: float = 0.5,
    prior: NDArray[np.floating] | None = None,
) -> NDArray[np.float64]:
    """Expected tumor volume each lattice point would add if sensed now (mm³).

    Parameters
    ----------
    occupancy : (Q,) float — map occupancy mean μ at the query lattice, in [0, 1].
    observed : (Q,) bool — lattice points already inside a sensed cone.
    point_volume_mm3 : float — volume one lattice point stands for (``lattice_mm³``).
    base_rate, prior : μ is recalibrated from the map's prior ``prior`` (None: ½) to
        ``base_rate`` (:func:`calibrate`); the identity for ½ and None.

    Returns
    -------
    (Q,) float64 — ``v_q μ(q)`` where unobserved, 0 where observed.
    """
    mu = np.asarray(occupancy, dtype=np.float64)
    if base_rate != 0.5 or prior is not None:
        mu = calibrate(mu, base_rate, prior)
    w = mu * np.asarray(point_volume_mm3, dtype=np.float64)
    return np.where(np.asarray(observed, dtype=bool), 0.0, w)


def calibrate(
    occupancy: NDArray[np.floating],
    base_rate: float,
    prior: NDArray[np.floating] | None = None,
) -> NDArray[np.float64]:
    """Replace the map's prior odds by a base rate.

    ``logit μ' = logit μ − logit π + logit ρ``: the map's posterior odds are its
    likelihood ratio times its prior odds ``π : (1 − π)``, so this swaps in prior odds
    ``ρ : (1 − ρ)``. ``prior`` is π per point (:attr:`PlanContext.map_prior`); None is
    the zero-mean weight prior's π = ½. With π = ½, ``ρ = ½`` is the identity.
    Unexplored tissue then counts ``ρ``, tissue next to a found tumor close to 1.
    """
    mu = np.clip(np.asarray(occupancy, dtype=np.float64), 1e-12, 1 - 1e-12)
    z = np.log(mu / (1 - mu)) + math.log(base_rate / (1 - base_rate))
    if prior is not None:
        pi = np.clip(np.asarray(prior, dtype=np.float64), 1e-12, 1 - 1e-12)
        z = z - np.log(pi / (1 - pi))
    return np.asarray(1.0 / (1.0 + np.exp(-z)), dtype=np.float64)


def expected_new_volume(
    incidence: sparse.csr_matrix,
    occupancy: NDArray[np.floating],
    observed: NDArray[np.bool_],
    point_volume_mm3: float,
) -> NDArray[np.float64]:
    """``G(V)``: expected newly observed tumor volume of each vertex's cone (mm³).

    Parameters
    ----------
    incidence : (N, Q) csr bool — lattice points inside each vertex's cone.
    occupancy, observed, point_volume_mm3 : see :func:`unobserved_weights`.

    Returns
    -------
    (N,) float64, ≥ 0.
    """
    w = unobserved_weights(occupancy, observed, point_volume_mm3)
    return np.asarray(incidence @ w, dtype=np.float64).ravel()


def path_new_volume(
    incidence: sparse.csr_matrix, path: list[int] | NDArray[np.int64], weights: NDArray[np.float64]
) -> float:
    """Expected new tumor volume of the union of the cones at ``path``'s vertices (mm³).

    ``weights`` are :func:`unobserved_weights`; a lattice point seen by several cones
    of the path counts once.
    """
    return float(weights[cone_union(incidence, path)].sum())


def cone_union(
    incidence: sparse.csr_matrix, rows: list[int] | NDArray[np.int64]
) -> NDArray[np.int64]:
    """Lattice points inside any of the cones of vertices ``rows`` (sorted, unique).

    A mark over the lattice instead of sorting the concatenated rows (as ``np.unique``
    would): the same sorted ids, in time linear in the rows' points plus the lattice
    (:func:`~anatomap.planner.kernels.csr_rows_union`).
    """
    if len(rows) == 0:
        return np.zeros(0, dtype=np.int64)
    return csr_rows_union(incidence.indptr, incidence.indices, rows, incidence.shape[1])
