"""The simulated sensing world of one scenario: the sensor and what it precomputes.

A :class:`World` is built once per (scenario, sensor, map settings) and shared by every
episode on it. It holds

- the **query lattice**: points on a regular ``lattice_mm`` grid inside the organ and
  within the sensor's reach. The sensor observes these points (a cone samples the
  lattice points it contains, labelled from the ground truth at the point, or with
  ``sensor.cell_labels = "any"`` tumor when tumor lies in its cell), and EI is evaluated on
  them. A fixed world lattice (not a pose-attached template) lets the episode know which
  tissue has been seen; whether a re-seen point is fed to the map again is
  ``map.evidence`` (see :mod:`anatomap.planner.episode.loop`).
- the **vertex incidence**: which lattice points lie in each workspace vertex's cone
  (for the vertex values ``g(V)``);
- the tumor points and which of them any workspace cone can reach (detection is
  measured over reachable points; the reachable share is reported);
- the map's features of the lattice and of the evaluation points;
- a cache of the sensing poses along each travelled (directed) edge and what each sees
  (:meth:`World.sense_edge`), so re-travelled edges cost a lookup. The cache holds
  geometry only (lattice ids, each look's depth and lateral fraction); a noisy sensor's
  readings are drawn per look by :meth:`World.read` from the episode's RNG, never
  cached.

The part a planner may see is split off as :class:`SensingGeometry` (``world.geometry``):
the workspace, the sensor, the lattice and the cone incidence, but no label, tumor or
truth volume. The organ's extent (which lattice points lie inside the organ) is part of
the geometry: the pre-operative segmentation gives the organ; only the tumors are
unknown.
"""

from __future__ import annotations

import itertools
import math
import threading
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.spatial import cKDTree

from anatomap.planner.caching import EDGE_POSES_CACHE_SIZE, WORLD_CACHE_SIZE, BoundedCache
from anatomap.planner.config import EpisodeConfig, MapConfig, SensorConfig
from anatomap.planner.errors import ConfigError
from anatomap.planner.geometry.cone import Cone, LatticeIndex
from anatomap.planner.geometry.points import lattice_points
from anatomap.planner.kernels import chunk_candidates, cone_point_hits, csr_rows_union
from anatomap.planner.mapping.acquisition import CellIncidence
from anatomap.planner.mapping.hilbert_map import HilbertMap
from anatomap.planner.scenario import LABEL_ORGAN, LABEL_TUMOR, Scenario, Workspace
from anatomap.planner.search import Graph

__all__ = ["SensingGeometry", "SensingResult", "World", "build_world", "reading_likelihood"]


#: The map settings the world's cached features depend on.
_FEATURE_FIELDS = ("hinges", "hinge_layout", "length_scale_factor", "truncate", "lattice_mm")


def _same_features(a: MapConfig, b: MapConfig) -> bool:
    return all(getattr(a, f) == getattr(b, f) for f in _FEATURE_FIELDS)


@dataclass
class SensingResult:
    """What a batch of poses sensed, and the per-pose detections.

    ``observed`` lists the lattice ids inside each pose's cone, concatenated over the
    poses (an id appears once per pose that saw it: one *look*). ``tumor_hits`` are the
    tumor points newly inside each pose's cone (detection: truth side).

    The per-look fields, aligned with ``observed``:

    ``depth_fraction``, ``lateral_fraction`` (float, 0..1)
        Where the look lies in its cone: depth along the axis / sensor depth, and distance
        from the axis / the cone's radius at that depth. The simulated sensor fills them
        (geometry only, cached per edge); the noisy sensor's miss rate depends on them.
    ``readings`` (float, 0..1)
        The look's tumor probability P(tumor | reading) under the sensor's likelihood,
        which the map takes as a soft label. None: not read yet: :meth:`Episode.absorb`
        draws them from the episode's sensor RNG (:meth:`World.read`; the noiseless sensor
        reads the truth, 0 or 1). A robot (the service's sessions) reports its own, as
        labels (0/1) or probabilities.
    """

    observed: NDArray[np.int64]
    tumor_hits: list[NDArray[np.int64]]
    depth_fraction: NDArray[np.float64] | None = None
    lateral_fraction: NDArray[np.float64] | None = None
    readings: NDArray[np.float64] | None = None
    #: Looks of each pose (summing to ``len(observed)``); None: not known (then every
    #: pose is taken to be one ``planner.step_mm`` of travel).
    looks_per_pose: NDArray[np.int64] | None = None


def reading_likelihood(
    detect: NDArray[np.float64], false_positive_rate: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The soft labels of the two readings: P(tumor | reads tumor) and P(tumor | reads
    healthy), at prior odds 1:1, for looks with detection probability ``detect``
    (P(reads tumor | tumor)) and a false-positive rate f (P(reads tumor | healthy)):

    - reads tumor:   d / (d + f)
    - reads healthy: (1 − d) / ((1 − d) + (1 − f))

    Noiseless (d = 1, f = 0) gives 1 and 0.
    """
    d = np.asarray(detect, dtype=np.float64)
    f = float(false_positive_rate)
    pos = d / np.maximum(d + f, 1e-300)
    neg = (1.0 - d) / ((1.0 - d) + (1.0 - f))
    return pos, neg


class SensingGeometry:
    """What a planner may know of the world: the workspace graph, the sensor and the
    query lattice with each vertex cone's lattice points. No labels, no tumors, no
    truth volume: a planner that receives this cannot read the ground truth.

    Attributes
    ----------
    workspace : Workspace — poses, normals, edges and the resampling grid.
    positions_mm, normals : (N, 3) float64 — vertex positions (RAS mm) and inward normals.
    edges : (E, 2) int64; edge_lengths_mm : (E,) float64.
    graph : Graph — the workspace adjacency; vertex_tree : cKDTree over the positions.
    cone : Cone — the sensor.
    lattice : LatticeIndex — world lattice → query point id (−1: not a query point).
    query_points_mm : (Q, 3) float64 — lattice points inside the organ, in some cone.
    incidence : (N, Q) csr float64 of ones — lattice points inside each vertex's cone
        (float, so ``incidence @ weights`` sums without converting the matrix each call).
    """

    def __init__(
        self,
        workspace: Workspace,
        cone: Cone,
        lattice: LatticeIndex,
        query_points_mm: NDArray[np.float64],
        incidence: sparse.csr_matrix,
    ) -> None:
        self.workspace = workspace
        self.positions_mm = workspace.positions_mm
        self.normals = workspace.normals
        self.edges = workspace.edges
        self.edge_lengths_mm = workspace.edge_lengths_mm
        self.graph = Graph(workspace.n_vertices, workspace.edges)
        self.vertex_tree = cKDTree(workspace.positions_mm)
        self.cone = cone
        self.lattice = lattice
        self.query_points_mm = query_points_mm
        self.incidence = incidence
        self._incidence_csc: sparse.csc_matrix | None = None
        self._incidence_cells: CellIncidence | None = None
        self._distance_matrix: sparse.csr_matrix | None = None
        self._lock = threading.Lock()

    @property
    def incidence_csc(self) -> sparse.csc_matrix:
        """``incidence`` in column form (built once: column slices are cheap)."""
        with self._lock:
            if self._incidence_csc is None:
                self._incidence_csc = self.incidence.tocsc()
            return self._incidence_csc

    @property
    def incidence_cells(self) -> CellIncidence:
        """``incidence`` split over 2 × 2 × 2 lattice cells, for exact cone maxima
        reading about half the entries (built once; see :class:`CellIncidence`)."""
        with self._lock:
            if self._incidence_cells is None:
                ids = self.lattice.ids
                where = np.argwhere(ids >= 0)
                grid = np.zeros((len(self.query_points_mm), 3), dtype=np.int64)
                grid[ids[ids >= 0]] = where
                self._incidence_cells = CellIncidence.build(self.incidence, grid)
            return self._incidence_cells

    @property
    def distance_matrix(self) -> sparse.csr_matrix:
        """The workspace graph weighted by edge length (mm), for shortest-path searches
        (built once; treat as read-only)."""
        with self._lock:
            if self._distance_matrix is None:
                self._distance_matrix = self.graph.matrix(self.edge_lengths_mm)
            return self._distance_matrix


#: Points in spatial chunks: (ptr, ids, centres, radii); see World._tumor_chunks.
_Chunks = tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]


class World:
    """The simulated world of a scenario: its :class:`SensingGeometry` (``geometry``)
    plus the ground truth the noiseless sensor reads and detection is measured on.

    Planners get only ``geometry``; the episode loop, the sensor and the oracle's truth
    channel use the rest.
    """

    def __init__(self, scenario: Scenario, config: EpisodeConfig) -> None:
        self.scenario = scenario
        self.config = config
        cone = config.sensor.cone()
        ws = scenario.workspace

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
        inc = index.incidence(cone, ws.positions_mm, ws.normals, int(organ.sum()))
        reach = np.asarray(inc.sum(axis=0)).ravel() > 0
        keep = np.flatnonzero(reach)
        remap = np.full(int(organ.sum()), -1, dtype=np.int64)
        remap[keep] = np.arange(len(keep))
        inc = inc[:, keep].tocsr().astype(np.float64)
        inc.sort_indices()
        ids[organ] = remap
        query_points: NDArray[np.float64] = lat[organ][keep]
        self.geometry = SensingGeometry(
            ws, cone, LatticeIndex(origin, sp, ids.reshape(shape)), query_points, inc
        )
        g = self.geometry
        # The loop's shorthands (same objects as in ``geometry``).
        self.cone = cone
        self.workspace = ws
        self.positions_mm = g.positions_mm
        self.normals = g.normals
        self.edges = g.edges
        self.edge_lengths_mm = g.edge_lengths_mm
        self.graph = g.graph
        self.vertex_tree = g.vertex_tree
        self.lattice = g.lattice
        self.query_points_mm = g.query_points_mm
        self.incidence = g.incidence

        # Ground truth: lattice labels (what the sensor reads) and the tumor points.
        self.query_labels: NDArray[np.bool_] = (
            scenario.truth.lookup(self.query_points_mm) == LABEL_TUMOR
        )
        tp = scenario.tumor_points_mm
        if config.sensor.cell_labels == "any" and len(tp):
            # Partial volume: a point reads tumor when any tumor point lies in its cell.
            self.query_labels[self.lattice.cell_ids(tp)] = True
        self.tumor_points_mm = tp
        if len(tp):
            tinc = cone.incidence(ws.positions_mm, ws.normals, tp).tocsr()
            self.tumor_reachable = np.asarray(tinc.sum(axis=0)).ravel() > 0
            self.tumor_incidence = tinc
        else:
            self.tumor_reachable = np.zeros(0, dtype=bool)
            self.tumor_incidence = sparse.csr_matrix((ws.n_vertices, 0), dtype=bool)
        self.n_reachable = int(self.tumor_reachable.sum())
        # Lesions: the scenario's tumors, whose points are stacked in this order.
        bounds = np.cumsum([0, *(len(t.points_mm) for t in scenario.tumors)])
        self.lesion_slices = [slice(int(a), int(b)) for a, b in itertools.pairwise(bounds)]
        self.lesion_diameters_mm = [t.equivalent_diameter_mm for t in scenario.tumors]
        self.lesion_centroids_mm = [t.points_mm.mean(axis=0) for t in scenario.tumors]
        self._tumor_phi: tuple[sparse.csr_matrix, sparse.csr_matrix] | None = None

        # Map features of the lattice (rows reused for every observation).
        probe = HilbertMap(scenario.anatomy.box_min_mm, scenario.anatomy.box_max_mm, config.map)
        self.phi: sparse.csr_matrix = probe.features(self.query_points_mm)
        self.phi_sq: sparse.csr_matrix = self.phi.multiply(self.phi).tocsr()
        self._eval_phi: sparse.csr_matrix | None = None
        self._phi_csc: sparse.csc_matrix | None = None
        self._query_tree: cKDTree | None = None
        self._lock = threading.Lock()
        # The farthest a point in a cone can be from its apex (its slant length, with
        # the containment test's tolerance): bounds the tumor points an edge can see.
        cone = self.cone
        self._cone_reach_mm = math.sqrt(cone.depth_mm**2 + cone.radius_mm**2 + 1e-9) + 1e-6
        # The reachable tumor points in spatial chunks (lazy; see _tumor_chunks).
        self._chunks: _Chunks | None = None
        self._reach_ids = np.zeros(0, dtype=np.int64)
        # Lattice and tumor ids seen from the poses along an edge (see sense_edge).
        self._edge_poses: BoundedCache[tuple[int, int, int], _EdgePoses] = BoundedCache(
            EDGE_POSES_CACHE_SIZE
        )

    # ------------------------------------------------------------------ helpers
    def prepare(self) -> World:
        """Build now what episodes would otherwise build lazily on their first
        iterations — the incidence by column and by lattice cell, the lattice features
        by hinge, the tumor chunks and features, the distance graph, the map's coupling
        pattern — so no planning step pays for them (a session's first steps would).
        Returns the world. :func:`build_world` calls it."""
        self.geometry.incidence_csc  # noqa: B018 - build the caches
        self.geometry.incidence_cells  # noqa: B018
        self.geometry.distance_matrix  # noqa: B018
        self.phi_csc  # noqa: B018
        self._tumor_chunks()
        if len(self.tumor_points_mm):
            self.tumor_phi  # noqa: B018
        self.new_map()
        return self

    def new_map(self, config: MapConfig | None = None) -> HilbertMap:
        """An empty map over the anatomy box, with the run's map settings or
        ``config`` (whose lattice and kernel must be the run's: the world's features
        are computed with them)."""
        cfg = self.config.map if config is None else config
        if config is not None and not _same_features(cfg, self.config.map):
            raise ConfigError(
                "a planner's map must keep the run's lattice and kernel (map.hinges, "
                "hinge_layout, length_scale_factor, truncate, lattice_mm)"
            )
        a = self.scenario.anatomy
        return HilbertMap(a.box_min_mm, a.box_max_mm, cfg)

    @property
    def query_tree(self) -> cKDTree:
        """A KD-tree over the query lattice points (built once, shared by the trials)."""
        with self._lock:
            if self._query_tree is None:
                self._query_tree = cKDTree(self.query_points_mm)
            return self._query_tree

    @property
    def eval_phi(self) -> sparse.csr_matrix:
        with self._lock:
            if self._eval_phi is None:
                self._eval_phi = self.new_map().features(self.scenario.anatomy.eval_points_mm)
            return self._eval_phi

    @property
    def incidence_csc(self) -> sparse.csc_matrix:
        return self.geometry.incidence_csc

    @property
    def incidence_cells(self) -> CellIncidence:
        return self.geometry.incidence_cells

    @property
    def tumor_phi(self) -> tuple[sparse.csr_matrix, sparse.csr_matrix]:
        """Map features of the tumor points and their squares (evaluation only)."""
        with self._lock:
            if self._tumor_phi is None:
                phi = self.new_map().features(self.tumor_points_mm)
                self._tumor_phi = (phi, phi.multiply(phi).tocsr())
            return self._tumor_phi

    def lesion_occupancy(self, hmap: HilbertMap, k: int) -> NDArray[np.float64]:
        """The map's occupancy mean at lesion ``k``'s points (truth side: evaluation)."""
        phi, phi_sq = self.tumor_phi
        sl = self.lesion_slices[k]
        rows = np.arange(sl.start, sl.stop, dtype=np.int64)
        occ, _ = hmap.predict_rows(phi, phi_sq, rows)
        return occ

    def lesion_found(self, hmap: HilbertMap, k: int) -> bool:
        """Lesion ``k`` is found: occupancy > 0.5 on at least half of its points."""
        return bool(np.mean(self.lesion_occupancy(hmap, k) > 0.5) >= 0.5)

    def lesion_localisation_error_mm(
        self, occupancy: NDArray[np.float64], k: int, radius_mm: float = 20.0
    ) -> float:
        """Distance (mm) from lesion ``k``'s true centroid to the centroid of the lattice
        points within ``radius_mm`` of it, weighted by their occupancy above ½
        (``occupancy`` on the query lattice); NaN when none is above ½."""
        c = self.lesion_centroids_mm[k]
        near = np.linalg.norm(self.query_points_mm - c, axis=1) <= radius_mm
        w = np.clip(occupancy[near] - 0.5, 0.0, None)
        if not np.any(w > 0):
            return float("nan")
        centroid = (w[:, None] * self.query_points_mm[near]).sum(axis=0) / w.sum()
        return float(np.linalg.norm(centroid - c))

    @property
    def phi_csc(self) -> sparse.csc_matrix:
        """The lattice features by hinge (column slices: which points a hinge reaches)."""
        with self._lock:
            if self._phi_csc is None:
                self._phi_csc = self.phi.tocsc()
            return self._phi_csc

    def points_touching(self, hinges: NDArray[np.int64]) -> NDArray[np.int64]:
        """Query points whose features are non-zero at some of ``hinges`` (sorted): the
        points whose prediction changes when only those hinges' weights change."""
        csc = self.phi_csc
        return csr_rows_union(csc.indptr, csc.indices, hinges, len(self.query_points_mm))

    def vertices_seeing(self, points: NDArray[np.int64]) -> NDArray[np.int64]:
        """Vertices whose cone contains some of the query ``points`` (sorted)."""
        csc = self.incidence_csc
        return csr_rows_union(csc.indptr, csc.indices, points, self.graph.n)

    def edge_poses(self, u: int, v: int, n: int) -> _EdgePoses:
        """The ``n`` poses ``t = 1/n … 1`` travelling edge ``u → v`` (apex and axis
        interpolated exactly as the loop interpolates them) and what each sees: the
        lattice ids in its cone and the reachable tumor points in it. Computed once
        per directed edge and step count (cached), so sensing along an edge the probe
        has travelled before is a lookup."""
        return self._edge_poses.get_or_create((u, v, n), lambda: self._make_edge(u, v, n))

    def edge_pose_geometry(
        self, u: int, v: int, n: int
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The ``n`` poses ``t = 1/n … 1`` along edge ``u → v``: apexes (n, 3) mm,
        interpolated between the vertices, and unit axes (n, 3), the normals
        interpolated and normalised. The one formula of the loop's sensing poses."""
        a, b = self.positions_mm[u], self.positions_mm[v]
        t = np.arange(1, n + 1) / n
        apexes = a + t[:, None] * (b - a)
        axes = (1 - t)[:, None] * self.normals[u] + t[:, None] * self.normals[v]
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        return apexes, axes

    def tumor_hits(
        self,
        apexes: NDArray[np.float64],
        axes: NDArray[np.float64],
        candidates: NDArray[np.int64] | None = None,
    ) -> list[NDArray[np.int64]]:
        """The reachable tumor point ids (ascending) inside the cone of each pose (truth
        side). ``candidates``: a superset to test (default: the chunks whose ball comes
        within a cone's reach of the poses' bounding ball)."""
        n = len(apexes)
        if candidates is None:
            chunks = self._tumor_chunks()
            if chunks is None or not n:
                return [np.zeros(0, dtype=np.int64)] * n
            ptr, ids, centres, radii = chunks
            c = apexes.mean(axis=0)
            r = float(np.linalg.norm(apexes - c, axis=1).max())
            candidates = chunk_candidates(ptr, ids, centres, radii + r, c, c, self._cone_reach_mm)
        if not len(candidates):
            return [candidates] * n
        ptr, hit = cone_point_hits(
            self.tumor_points_mm,
            candidates,
            apexes,
            axes,
            depth_mm=self.cone.depth_mm,
            tan_half_angle=self.cone.tan_half_angle,
        )
        return [hit[ptr[k] : ptr[k + 1]] for k in range(n)]

    def _make_edge(self, u: int, v: int, n: int) -> _EdgePoses:
        apexes, axes = self.edge_pose_geometry(u, v, n)
        pose, ids = self.lattice.cone_points(self.cone, apexes, axes)
        bounds = np.searchsorted(pose, np.arange(n + 1))
        lattice_ids = [ids[bounds[k] : bounds[k + 1]] for k in range(n)]
        # Tumor points any of the poses' cones can hold lie within the cone's slant
        # length of the edge (the apexes run along it): test only those (usually few).
        near = self._tumor_points_near(self.positions_mm[u], self.positions_mm[v])
        tumor_ids = self.tumor_hits(apexes, axes, near)
        counts = np.array([len(x) for x in lattice_ids], dtype=np.int64)
        return _EdgePoses(
            apexes, np.concatenate(lattice_ids), lattice_ids, tumor_ids, axes, pose, counts
        )

    def _tumor_points_near(
        self, a: NDArray[np.float64], b: NDArray[np.float64]
    ) -> NDArray[np.int64]:
        """Reachable tumor point ids (ascending), a superset of those within a cone's
        slant length of the segment ``a``–``b``: the points of the chunks
        (:meth:`_tumor_chunks`) whose bounding ball comes that close."""
        chunks = self._tumor_chunks()
        if chunks is None:
            return self._reach_ids
        ptr, ids, centres, radii = chunks
        return chunk_candidates(ptr, ids, centres, radii, a, b, self._cone_reach_mm)

    def _tumor_chunks(
        self,
    ) -> (
        tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]] | None
    ):
        """The reachable tumor points grouped by a 16 mm grid: ``(ptr, ids, centres,
        radii)`` — chunk ``c``'s ids ``ids[ptr[c]:ptr[c + 1]]`` lie within ``radii[c]``
        of ``centres[c]``, so an edge farther than the cone's reach from a chunk's ball
        sees none of it (None: no reachable tumor point). Built once."""
        with self._lock:
            if self._chunks is None:
                reach = np.flatnonzero(self.tumor_reachable)
                self._reach_ids = reach
                if not len(reach):
                    return None
                pts = self.tumor_points_mm[reach]
                key = np.floor(pts / 16.0).astype(np.int64)
                _, chunk = np.unique(key, axis=0, return_inverse=True)
                chunk = chunk.ravel()
                order = np.argsort(chunk, kind="stable")
                counts = np.bincount(chunk)
                ptr = np.zeros(len(counts) + 1, dtype=np.int64)
                ptr[1:] = np.cumsum(counts)
                centres = np.stack(
                    [np.bincount(chunk, weights=pts[:, k]) / counts for k in range(3)], axis=1
                )
                radii = np.zeros(len(counts))
                np.maximum.at(radii, chunk, np.linalg.norm(pts - centres[chunk], axis=1))
                self._chunks = (ptr, reach[order], centres, radii)
            return self._chunks

    def look_geometry(
        self,
        apexes: NDArray[np.floating],
        axes: NDArray[np.floating],
        pose: NDArray[np.int64],
        ids: NDArray[np.int64],
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Depth fraction (depth / sensor depth) and lateral fraction (distance from the
        axis / cone radius at that depth) of each look ``(pose, lattice id)``, clipped to
        [0, 1]."""
        v = self.query_points_mm[ids] - apexes[pose]
        ax = axes[pose]
        along = np.einsum("ij,ij->i", v, ax)
        radial = np.linalg.norm(v - along[:, None] * ax, axis=1)
        depth = np.clip(along / self.cone.depth_mm, 0.0, 1.0)
        rim = np.maximum(along, 1e-9) * self.cone.tan_half_angle
        lateral = np.clip(radial / rim, 0.0, 1.0)
        return depth, lateral

    def read(
        self,
        res: SensingResult,
        rng: np.random.Generator | None,
        sensor: SensorConfig | None = None,
    ) -> NDArray[np.float64]:
        """Draw the readings of the looks of ``res`` and return their soft labels
        (P(tumor | reading), see :func:`reading_likelihood`).

        The noiseless sensor reads the truth (0 or 1, no draw). The noisy one: a tumor
        point is read as tumor with probability ``d = (1 − miss(depth)) · (1 −
        lateral_falloff · r²)``, ``miss`` interpolated linearly from
        ``sensor.miss_rate_surface`` at depth 0 to ``sensor.miss_rate_deep`` at full
        depth; a healthy point reads tumor with probability ``false_positive_rate``. One
        uniform draw per look from ``rng`` (the episode's), in look order. ``sensor``:
        the episode's sensor settings (default: the world's).
        """
        truth = self.query_labels[res.observed]
        s = self.config.sensor if sensor is None else sensor
        if not s.noisy:
            return truth.astype(np.float64)
        if rng is None:
            raise ValueError("a noisy sensor needs the episode's RNG to draw its readings")
        if res.depth_fraction is None or res.lateral_fraction is None:
            raise ValueError("a noisy reading needs the looks' depth and lateral fractions")
        detect = self.detection_probability(res.depth_fraction, res.lateral_fraction, s)
        p_tumor = np.where(truth, detect, s.false_positive_rate)
        reads_tumor = rng.random(len(truth)) < p_tumor
        pos, neg = reading_likelihood(detect, s.false_positive_rate)
        return np.where(reads_tumor, pos, neg)

    def detection_probability(
        self,
        depth_fraction: NDArray[np.float64],
        lateral_fraction: NDArray[np.float64],
        sensor: SensorConfig | None = None,
    ) -> NDArray[np.float64]:
        """P(reads tumor | tumor) of looks at these depth and lateral fractions."""
        s = self.config.sensor if sensor is None else sensor
        miss = s.miss_rate_surface + (s.miss_rate_deep - s.miss_rate_surface) * depth_fraction
        return (1.0 - miss) * (1.0 - s.lateral_falloff * lateral_fraction**2)

    def sense_edge(
        self, u: int, v: int, n: int, detected: NDArray[np.bool_], *, geometry: bool = True
    ) -> tuple[SensingResult, NDArray[np.float64]]:
        """Sense at the ``n`` poses ``t = 1/n … 1`` travelling from ``u`` to ``v``:
        what :meth:`sense` returns at those poses, from the edge cache. ``detected``
        marks the tumor points already detected (not reported again). ``geometry``:
        fill the looks' depth and lateral fractions (a noisy sensor needs them; they
        are computed on first use per edge, so a noiseless episode never pays for
        them). Returns the result and the poses' apexes (n, 3)."""
        poses = self.edge_poses(u, v, n)
        new = detected.copy()
        hits: list[NDArray[np.int64]] = []
        for ids in poses.tumor_ids:
            ids = ids[~new[ids]]
            new[ids] = True
            hits.append(ids)
        depth, lateral = poses.fractions(self) if geometry else (None, None)
        res = SensingResult(
            observed=poses.observed,
            tumor_hits=hits,
            depth_fraction=depth,
            lateral_fraction=lateral,
            looks_per_pose=poses.looks_per_pose,
        )
        return res, poses.apexes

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
        pose, ids = self.lattice.cone_points(self.cone, apexes, axes)
        depth, lateral = self.look_geometry(apexes, axes, pose, ids)
        tp = self.tumor_points_mm
        hits: list[NDArray[np.int64]] = []
        for k in range(len(apexes)):
            if len(undetected):
                inside = self.cone.contains(apexes[k], axes[k], tp[undetected])
                hits.append(undetected[inside])
                undetected = undetected[~inside]
            else:
                hits.append(np.zeros(0, np.int64))
        return SensingResult(
            observed=ids,
            tumor_hits=hits,
            depth_fraction=depth,
            lateral_fraction=lateral,
            looks_per_pose=np.bincount(pose, minlength=len(apexes)).astype(np.int64),
        )


@dataclass(frozen=True)
class _EdgePoses:
    """The sensing poses along one directed edge and what each one sees."""

    apexes: NDArray[np.float64]
    #: The lattice ids of every pose, concatenated in pose order (as :meth:`World.sense`).
    observed: NDArray[np.int64]
    lattice_ids: list[NDArray[np.int64]]
    tumor_ids: list[NDArray[np.int64]]
    #: The poses' unit axes (n, 3), and each look's pose (aligned with ``observed``).
    axes: NDArray[np.float64]
    pose: NDArray[np.int64]
    looks_per_pose: NDArray[np.int64]
    _fractions: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = field(
        default_factory=dict, repr=False, compare=False
    )

    def fractions(self, world: World) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Per look: depth / sensor depth, and distance from the axis / cone radius at
        that depth (:meth:`World.look_geometry`; geometry only, computed once)."""
        got = self._fractions.get("looks")
        if got is None:
            got = world.look_geometry(self.apexes, self.axes, self.pose, self.observed)
            self._fractions["looks"] = got
        return got


_WORLDS: BoundedCache[tuple[str, str], World] = BoundedCache(WORLD_CACHE_SIZE)


def build_world(scenario: Scenario, config: EpisodeConfig) -> World:
    """The :class:`World` of ``scenario`` under ``config``'s sensor and map settings
    (cached per process, the :data:`~anatomap.planner.caching.WORLD_CACHE_SIZE` most
    recently used; the cache holds the scenario, so its ``id()`` stays unique), with
    its lazy structures built (:meth:`World.prepare`)."""
    key = (f"{scenario.id}:{id(scenario)}", repr((config.sensor, config.map)))
    return _WORLDS.get_or_create(key, lambda: World(scenario, config).prepare())
