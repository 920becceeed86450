"""The simulated sensing world of one scenario: the noiseless sensor and what it precomputes.

A :class:`World` is built once per (scenario, sensor, map settings) and shared by every
episode on it. It holds

- the **query lattice**: points on a regular ``lattice_mm`` grid inside the organ and
  within the sensor's reach. The sensor observes these points (a cone samples the
  lattice points it contains, labelled from the ground truth), and EI is evaluated on
  them. Sampling a fixed world lattice instead of a pose-attached template makes
  re-observing a point a no-op: the sensor is noiseless, so seeing the same tissue again
  carries no new information and must not be counted twice by the map.
- the **vertex incidence**: which lattice points lie in each workspace vertex's cone
  (for the vertex values ``g(V)``);
- the tumor points and which of them any workspace cone can reach (detection is
  measured over reachable points; the reachable share is reported);
- the map's features of the lattice and of the evaluation points.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.spatial import cKDTree

from planner.config import EpisodeConfig
from planner.geometry import lattice_points
from planner.hilbert_map import HilbertMap
from planner.scenario import LABEL_ORGAN, LABEL_TUMOR, Scenario
from planner.search import Graph
from planner.sensor import Cone, LatticeIndex

__all__ = ["SensingResult", "World", "build_world"]


@dataclass
class SensingResult:
    """What a batch of poses sensed, and the per-pose detections.

    ``observed`` lists the lattice ids inside each pose's cone, concatenated over the
    poses (an id appears once per pose that saw it).
    """

    observed: NDArray[np.int64]
    tumor_hits: list[NDArray[np.int64]]


class World:
    """Precomputed sensing geometry of a scenario (see the module docstring)."""

    def __init__(self, scenario: Scenario, config: EpisodeConfig) -> None:
        self.scenario = scenario
        self.config = config
        self.cone: Cone = config.sensor
        ws = scenario.workspace
        self.positions_mm = ws.positions_mm
        self.normals = ws.normals
        self.edges = ws.edges
        self.edge_lengths_mm = ws.edge_lengths_mm
        self.graph = Graph(ws.n_vertices, ws.edges)
        self.vertex_tree = cKDTree(ws.positions_mm)

        # Query lattice: inside the organ and inside at least one vertex cone.
        sp = config.map.lattice_mm
        box_min, box_max = scenario.anatomy.box_min_mm, scenario.anatomy.box_max_mm
        axes_1d = [np.arange(lo + sp / 2, hi, sp) for lo, hi in zip(box_min, box_max, strict=True)]
        shape = tuple(len(a) for a in axes_1d)
        origin = np.array([a[0] for a in axes_1d])
        lat = lattice_points(box_min, box_max, sp)
        organ = scenario.truth.lookup(lat) >= LABEL_ORGAN
        ids = np.full(len(lat), -1, dtype=np.int64)
        ids[organ] = np.arange(int(organ.sum()))
        index = LatticeIndex(origin, sp, ids.reshape(shape))
        inc = index.incidence(self.cone, ws.positions_mm, ws.normals, int(organ.sum()))
        reach = np.asarray(inc.sum(axis=0)).ravel() > 0
        keep = np.flatnonzero(reach)
        remap = np.full(int(organ.sum()), -1, dtype=np.int64)
        remap[keep] = np.arange(len(keep))
        inc = inc[:, keep].tocsr()
        inc.sort_indices()
        ids[organ] = remap
        self.lattice = LatticeIndex(origin, sp, ids.reshape(shape))
        self.query_points_mm: NDArray[np.float64] = lat[organ][keep]
        self.query_labels: NDArray[np.bool_] = (
            scenario.truth.lookup(self.query_points_mm) == LABEL_TUMOR
        )
        self.incidence: sparse.csr_matrix = inc

        # Tumor points; reachable = inside some vertex cone.
        tp = scenario.tumor_points_mm
        self.tumor_points_mm = tp
        if len(tp):
            tinc = self.cone.incidence(ws.positions_mm, ws.normals, tp).tocsr()
            self.tumor_reachable = np.asarray(tinc.sum(axis=0)).ravel() > 0
            self.tumor_incidence = tinc
        else:
            self.tumor_reachable = np.zeros(0, dtype=bool)
            self.tumor_incidence = sparse.csr_matrix((ws.n_vertices, 0), dtype=bool)
        self.n_reachable = int(self.tumor_reachable.sum())

        # Map features of the lattice (rows reused for every observation).
        probe = HilbertMap(scenario.anatomy.box_min_mm, scenario.anatomy.box_max_mm, config.map)
        self.phi: sparse.csr_matrix = probe.features(self.query_points_mm)
        self.phi_sq: sparse.csr_matrix = self.phi.multiply(self.phi).tocsr()
        self._eval_phi: sparse.csr_matrix | None = None
        self._incidence_csc: sparse.csc_matrix | None = None
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ helpers
    def new_map(self) -> HilbertMap:
        a = self.scenario.anatomy
        return HilbertMap(a.box_min_mm, a.box_max_mm, self.config.map)

    @property
    def eval_phi(self) -> sparse.csr_matrix:
        with self._lock:
            if self._eval_phi is None:
                self._eval_phi = self.new_map().features(self.scenario.anatomy.eval_points_mm)
            return self._eval_phi

    @property
    def incidence_csc(self) -> sparse.csc_matrix:
        """``incidence`` in column form (built once: column slices are cheap)."""
        with self._lock:
            if self._incidence_csc is None:
                self._incidence_csc = self.incidence.tocsc()
            return self._incidence_csc

    def sense(
        self,
        apexes_mm: NDArray[np.floating],
        axes: NDArray[np.floating],
        undetected: NDArray[np.int64],
    ) -> SensingResult:
        """Sense at each pose: lattice points observed, and which ``undetected`` tumor
        point ids each pose's cone contains."""
        apexes = np.atleast_2d(np.asarray(apexes_mm, dtype=np.float64))
        axes = np.atleast_2d(np.asarray(axes, dtype=np.float64))
        _, ids = self.lattice.cone_points(self.cone, apexes, axes)
        tp = self.tumor_points_mm
        hits: list[NDArray[np.int64]] = []
        for k in range(len(apexes)):
            if len(undetected):
                inside = self.cone.contains(apexes[k], axes[k], tp[undetected])
                hits.append(undetected[inside])
                undetected = undetected[~inside]
            else:
                hits.append(np.zeros(0, np.int64))
        return SensingResult(observed=ids, tumor_hits=hits)


_CACHE: OrderedDict[tuple[str, str], World] = OrderedDict()
_CACHE_LOCK = threading.Lock()


def build_world(scenario: Scenario, config: EpisodeConfig, *, cache_size: int = 3) -> World:
    """The :class:`World` of ``scenario`` under ``config`` (cached per process)."""
    key_cfg = repr((config.sensor, config.map))
    key = (scenario.id + ":" + str(id(scenario)), key_cfg)
    with _CACHE_LOCK:
        world = _CACHE.get(key)
        if world is not None:
            _CACHE.move_to_end(key)
            return world
    world = World(scenario, config)
    with _CACHE_LOCK:
        _CACHE[key] = world
        while len(_CACHE) > cache_size:
            _CACHE.popitem(last=False)
    return world
