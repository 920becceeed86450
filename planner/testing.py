"""Tiny scenarios and configs for tests and examples: episodes run in about a second."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy import sparse

from anatomap.planner.config import EpisodeConfig, MapConfig
from anatomap.planner.geometry.cone import Cone, LatticeIndex
from anatomap.planner.mapping.hilbert_map import HilbertMap
from anatomap.planner.planning.registry import ENTRY_POINT_GROUP
from anatomap.planner.scenario import Scenario
from anatomap.planner.scenario.synthetic import SyntheticSpec, make_synthetic

__all__ = [
    "EXAMPLE_PLUGIN",
    "EXAMPLE_PLUGIN_METHOD",
    "TINY_SPEC",
    "install_example_plugin",
    "tiny_config",
    "tiny_scenario",
]

#: A 100 mm × 100 mm patch on a 25 × 25 grid with one or two tumors.
TINY_SPEC = SyntheticSpec(
    size_mm=100.0, grid=25, n_tumors=(1, 2), radius_mm=(6.0, 9.0), eval_spacing_mm=3.0
)


def tiny_scenario(seed: int = 0, layout: int = 0) -> Scenario:
    """A small synthetic scenario (625 vertices), id ``tiny-<seed>-<layout>``."""
    scn = make_synthetic(layout, seed=seed, spec=TINY_SPEC)
    return Scenario(
        id=f"tiny-{seed}-{layout}",
        workspace=scn.workspace,
        tumors=scn.tumors,
        truth=scn.truth,
        anatomy=scn.anatomy,
        meta={**scn.meta, "source": "synthetic-tiny"},
        surface=scn.surface,
    )


def tiny_config(**sections: dict) -> EpisodeConfig:
    """A coarse map (9 × 9 × 6 hinges, 4 mm lattice) so tiny episodes are fast."""
    cfg = EpisodeConfig(map=MapConfig(hinges=(9, 9, 6), lattice_mm=4.0))
    return cfg.replace(**sections) if sections else cfg


#: The example plugin distribution: its package and the method it registers.
EXAMPLE_PLUGIN = "anatomap_nearest_plugin"
EXAMPLE_PLUGIN_METHOD = "nearest-unsensed"

_EXAMPLE_PLUGIN_SOURCE = '''
"""A third-party planner: the nearest vertex whose cone still has unsensed tissue."""

import numpy as np
from scipy.sparse import csgraph

from anatomap.planner.planning.base import PlanContext, unwind


class NearestUnsensed:
    name = "nearest-unsensed"

    def __init__(self, config):
        self.replan_mm = config.planner.replan_mm

    def next_path(self, ctx: PlanContext, current: int):
        geo = ctx.geometry
        unsensed = np.asarray(geo.incidence @ (~ctx.observed).astype(float)).ravel()
        dist, pred = csgraph.dijkstra(
            geo.graph.matrix(geo.edge_lengths_mm),
            directed=True,
            indices=current,
            return_predecessors=True,
        )
        dist[(unsensed <= 0) | ~np.isfinite(dist)] = np.inf
        dist[current] = np.inf
        goal = int(np.argmin(dist))
        if not np.isfinite(dist[goal]):
            return [current], current
        return unwind(pred, current, goal), goal
'''


def install_example_plugin(site: Path) -> str:
    """Install a tiny distribution the way an installer leaves it in site-packages: the
    package and its ``.dist-info`` with METADATA and entry_points.txt, which
    ``importlib.metadata`` discovers on ``sys.path``. Put ``site`` on ``PYTHONPATH`` and
    the planner runs in ``anatomap evaluate --methods nearest-unsensed`` and REST jobs.
    Returns the method name."""
    pkg = site / EXAMPLE_PLUGIN
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(textwrap.dedent(_EXAMPLE_PLUGIN_SOURCE))
    info = site / f"{EXAMPLE_PLUGIN}-0.1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {EXAMPLE_PLUGIN}\nVersion: 0.1.0\nRequires-Dist: anatomap\n"
    )
    (info / "entry_points.txt").write_text(
        f"[{ENTRY_POINT_GROUP}]\n{EXAMPLE_PLUGIN_METHOD} = {EXAMPLE_PLUGIN}:NearestUnsensed\n"
    )
    (info / "RECORD").write_text("")
    (info / "top_level.txt").write_text(EXAMPLE_PLUGIN + "\n")
    return EXAMPLE_PLUGIN_METHOD


# Numpy references of the compiled kernels (anatomap.planner.kernels), for tests.


def reference_features(map_: HilbertMap, points_mm: NDArray[np.floating]) -> sparse.csr_matrix:
    """:meth:`HilbertMap.features` in vectorised numpy: the reference the compiled
    support loop is tested against (bit for bit)."""
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    ell = map_.length_scale_mm
    cut = map_.config.truncate * ell
    shape = np.array(map_.shape)
    half = np.ceil(cut / map_.spacing_mm).astype(int)
    offsets = np.stack(
        np.meshgrid(*[np.arange(-h, h + 1) for h in half], indexing="ij"), -1
    ).reshape(-1, 3)
    base = np.rint((pts - map_.box_min_mm) / map_.spacing_mm).astype(np.int64)
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    rows_out: list[NDArray[np.int64]] = []
    cols_out: list[NDArray[np.int64]] = []
    vals_out: list[NDArray[np.float64]] = []
    chunk = max(1, 400_000 // len(offsets))
    for s in range(0, len(pts), chunk):
        b = base[s : s + chunk]
        idx = b[:, None, :] + offsets[None, :, :]  # (c, S, 3)
        valid = np.all((idx >= 0) & (idx < shape), axis=2)
        hin = map_.box_min_mm + idx * map_.spacing_mm
        d2 = np.sum((hin - pts[s : s + chunk, None, :]) ** 2, axis=2)
        keep = valid & (d2 <= cut * cut)
        r, o = np.nonzero(keep)
        rows_out.append(r + s)
        cols_out.append(idx[r, o] @ strides)
        vals_out.append(np.exp(-d2[r, o] / (2.0 * ell * ell)))
    rows = np.concatenate(rows_out) if rows_out else np.zeros(0, np.int64)
    cols = np.concatenate(cols_out) if cols_out else np.zeros(0, np.int64)
    vals = np.concatenate(vals_out) if vals_out else np.zeros(0)
    return sparse.csr_matrix((vals, (rows, cols)), shape=(len(pts), map_.n_hinges))


def reference_cone_points(
    lattice: LatticeIndex,
    cone: Cone,
    apexes_mm: NDArray[np.floating],
    axes: NDArray[np.floating],
    *,
    batch: int = 32,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """:meth:`LatticeIndex.cone_points` in vectorised numpy: the reference the
    compiled loop is tested against (exactly).

    Returns
    -------
    pose : (K,) int64 — pose index of each hit, non-decreasing.
    ids : (K,) int64 — lattice point id of each hit.
    """
    apexes = np.atleast_2d(np.asarray(apexes_mm, dtype=np.float64))
    axes = np.atleast_2d(np.asarray(axes, dtype=np.float64))
    c, radius = cone.enclosing_ball()
    offsets = lattice._ball_offsets(radius)
    shape = np.array(lattice.ids.shape)
    flat = lattice.ids.ravel()
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    tan2 = cone.tan_half_angle**2
    poses: list[NDArray[np.int64]] = []
    hits: list[NDArray[np.int64]] = []
    for s in range(0, len(apexes), batch):
        a = apexes[s : s + batch]
        x = axes[s : s + batch]
        centre = np.rint((a + c * x - lattice.origin_mm) / lattice.spacing_mm).astype(np.int64)
        cells = centre[:, None, :] + offsets[None, :, :]  # (b, S, 3)
        valid = np.all((cells >= 0) & (cells < shape), axis=2)
        v = lattice.origin_mm + cells * lattice.spacing_mm - a[:, None, :]
        t = np.einsum("bsi,bi->bs", v, x)
        r2 = np.einsum("bsi,bsi->bs", v, v) - t * t
        inside = valid & (t >= 0.0) & (t <= cone.depth_mm) & (r2 <= t * t * tan2 + 1e-9)
        b_idx, s_idx = np.nonzero(inside)
        ids = flat[cells[b_idx, s_idx] @ strides]
        ok = ids >= 0
        poses.append(b_idx[ok] + s)
        hits.append(ids[ok])
    if not poses:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(poses), np.concatenate(hits)
