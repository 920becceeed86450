"""The web page for people, served at ``/ui/`` from files in the package.

Two routers, mounted by :func:`anatomap.service.app.create_app`:

- :data:`pages` (no token needed): ``/ui/`` (the single page), ``/ui/static/<file>``
  (plain ES modules and CSS from ``service/ui/static/``) and ``/ui/vendor/plotly.min.js``
  (plotly's bundled JS, served from the installed ``plotly`` package). These hold no
  data, only code; without a token the page shows nothing but the token prompt.
- :data:`api` (behind the API's bearer token, like every data route): JSON the page
  needs that the REST API does not carry in a browser-friendly form:

  ``GET /ui/api/scenarios/{id}/geometry``  liver mesh (decimated to at most
      :data:`MAX_FACES` triangles), tumor points, workspace vertices with the number of
      tumor points each vertex's cone reaches (default sensor) and its graph component,
      the anatomy box;
  ``GET /ui/api/jobs/{id}/occupancy``  a maximum-intensity projection of the occupancy
      map of the latest (or a given) iteration, read from the job's MCAP log;
  ``GET /ui/api/reports``  ``report.html`` files found in the data folder;
  ``GET /ui/api/reports/file?path=...``  one of them.

No page or route refers to any other host: every script, style and request is
same-origin, and each page carries a Content-Security-Policy that says so.
"""

from __future__ import annotations

import asyncio
import io
import os
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Query
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, RedirectResponse
from numpy.typing import NDArray

from anatomap.planner.errors import AnatomapError, ScenarioError
from anatomap.service.deps import JobStoreDep, SettingsDep
from anatomap.service.errors import JobConflict, JobNotFound
from anatomap.service.jobfiles import JOB_ID_PATTERN, JobFiles
from anatomap.service.jobs_service import get_job, manifest_of
from anatomap.service.mcaplog import size_path
from anatomap.service.models import SCENARIO_ID_PATTERN

__all__ = ["MAX_FACES", "STATIC", "api", "pages", "plotly_js"]

STATIC = Path(__file__).resolve().parent / "static"
#: Largest liver mesh sent to the page (vertex clustering above this).
MAX_FACES = 40_000
#: At most this many reports are listed, found at most this deep under the data folder.
MAX_REPORTS = 200
REPORT_DEPTH = 4
REPORT_NAME = "report.html"

#: Same-origin only: scripts, styles, data requests; plotly needs inline styles and blob
#: workers/images. A report opens in a sandboxed ``blob:`` frame, which inherits this
#: policy, and a report is one file of inline scripts: hence ``'unsafe-inline'`` (the
#: page itself has no inline script and writes server text as text, never as HTML).
CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data: blob:; connect-src 'self'; worker-src 'self' blob:; "
    "frame-src 'self' blob:; object-src 'none'; base-uri 'none'; form-action 'self'"
)
_HEADERS = {
    "Content-Security-Policy": CSP,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}
#: A report is self-contained: inline scripts and styles, nothing fetched.
_REPORT_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; "
        "img-src data: blob:; worker-src blob:; base-uri 'none'; form-action 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
}
_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css"}


class UiNotFound(JobNotFound):
    """No such UI file or report (404)."""


pages = APIRouter(prefix="/ui", include_in_schema=False)
api = APIRouter(prefix="/ui/api", include_in_schema=False)


def plotly_js() -> Path:
    """plotly.js as the installed ``plotly`` Python package ships it."""
    path = Path(str(resources.files("plotly") / "package_data" / "plotly.min.js"))
    if not path.is_file():
        raise FileNotFoundError(f"{path}: plotly's bundled plotly.min.js is missing")
    return path


# ---------------------------------------------------------------------------- pages
@pages.get("")
def ui_root() -> RedirectResponse:
    return RedirectResponse("/ui/", status_code=307)


@pages.get("/")
def ui_index() -> FileResponse:
    return FileResponse(STATIC / "index.html", media_type="text/html", headers=_HEADERS)


def _static_files() -> dict[str, Path]:
    return {p.name: p for p in STATIC.iterdir() if p.suffix in _TYPES and p.is_file()}


@pages.get("/static/{name}")
def ui_static(name: Annotated[str, PathParam(max_length=64)]) -> FileResponse:
    path = _static_files().get(name)
    if path is None:
        raise UiNotFound(f"no UI file {name!r}")
    return FileResponse(path, media_type=_TYPES[path.suffix], headers=_HEADERS)


@pages.get("/vendor/plotly.min.js")
def ui_plotly() -> FileResponse:
    headers = {**_HEADERS, "Cache-Control": "public, max-age=86400"}
    return FileResponse(plotly_js(), media_type="text/javascript", headers=headers)


# ------------------------------------------------------------------------------ api
ScenarioId = Annotated[str, PathParam(pattern=SCENARIO_ID_PATTERN, max_length=128)]
JobId = Annotated[str, PathParam(pattern=JOB_ID_PATTERN, description="32 hex digits")]


@api.get("/scenarios/{scenario_id}/geometry")
async def scenario_geometry(scenario_id: ScenarioId, settings: SettingsDep) -> dict[str, Any]:
    """What the 3D view draws (mm, world frame)."""
    manifest_of(settings, scenario_id)  # 404 naming the id, never a server path
    return await asyncio.to_thread(_geometry, settings.scenario_store, scenario_id)


def _geometry(store: Path, scenario_id: str) -> dict[str, Any]:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from anatomap.planner.config import SensorConfig
    from anatomap.planner.scenario import grid_faces, load_scenario, scenario_dir

    try:
        scn = load_scenario(scenario_dir(store, scenario_id))
    except ScenarioError as exc:
        message = str(exc).replace(str(store / scenario_id), f"scenario {scenario_id!r}")
        raise ScenarioError(message.replace(str(store), "<store>")) from None
    ws = scn.workspace
    if scn.surface is not None:
        vertices, faces = scn.surface.vertices_mm, scn.surface.faces
        mesh_source = "surface"
    else:
        vertices, faces = ws.positions_mm, grid_faces(ws.grid_ij)
        mesh_source = "workspace grid"
    full_faces = len(faces)
    vertices, faces = decimate(vertices, faces, MAX_FACES)
    tumors = scn.tumor_points_mm
    reach = np.zeros(ws.n_vertices, dtype=np.int64)
    if len(tumors):
        incidence = SensorConfig().cone().incidence(ws.positions_mm, ws.normals, tumors)
        reach = np.asarray(incidence.sum(axis=1)).ravel().astype(np.int64)
    n = ws.n_vertices
    adj = coo_matrix((np.ones(len(ws.edges)), (ws.edges[:, 0], ws.edges[:, 1])), shape=(n, n))
    _, component = connected_components(adj, directed=False)
    main = np.bincount(component).argmax()
    tumor_of = np.concatenate(
        [np.full(len(t.points_mm), k, dtype=np.int64) for k, t in enumerate(scn.tumors)]
        or [np.zeros(0, dtype=np.int64)]
    )
    return {
        "id": scn.id,
        "mesh": {
            "source": mesh_source,
            "faces_total": full_faces,
            "vertices_mm": _round(vertices),
            "faces": faces.tolist(),
        },
        "tumors": {"points_mm": _round(tumors), "tumor": tumor_of.tolist()},
        "workspace": {
            "positions_mm": _round(ws.positions_mm),
            "tumor_points_in_reach": reach.tolist(),
            "in_main_component": (component == main).tolist(),
            "sensor": {"depth_mm": SensorConfig().depth_mm},
        },
        "anatomy_box_mm": [_round(scn.anatomy.box_min_mm), _round(scn.anatomy.box_max_mm)],
        "counts": scn.counts(),
        "meta": scn.meta,
    }


def _round(a: NDArray[np.floating]) -> Any:
    return np.round(np.asarray(a, dtype=np.float64), 2).tolist()


def decimate(
    vertices: NDArray[np.floating], faces: NDArray[np.integer], max_faces: int
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Vertex clustering: merge vertices on a grid until at most ``max_faces`` triangles
    remain (degenerate and duplicate triangles dropped). A mesh already small enough is
    returned as it is."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) <= max_faces:
        return v, f
    extent = float(np.max(v.max(axis=0) - v.min(axis=0))) or 1.0
    cell = extent / 512.0
    for _ in range(40):
        keys = np.floor((v - v.min(axis=0)) / cell).astype(np.int64)
        _, cluster, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        cluster = cluster.ravel()
        sums = np.zeros((len(counts), 3))
        np.add.at(sums, cluster, v)
        merged = sums / counts[:, None]
        g = cluster[f]
        ok = (g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 0] != g[:, 2])
        g = np.unique(g[ok], axis=0)
        if len(g) <= max_faces:
            used, inverse = np.unique(g, return_inverse=True)
            return merged[used], inverse.reshape(g.shape).astype(np.int64)
        cell *= 1.25
    raise ScenarioError("surface mesh: could not be simplified for display")


@api.get("/jobs/{job_id}/occupancy")
async def job_occupancy(
    job_id: JobId,
    settings: SettingsDep,
    store: JobStoreDep,
    iteration: Annotated[int | None, Query(ge=0, le=1_000_000)] = None,
    axis: Literal["x", "y", "z"] | None = None,
) -> dict[str, Any]:
    """Maximum-intensity projection of the occupancy mean (query lattice) along ``axis``
    (default: the lattice's thinnest axis), at ``iteration`` (default: the latest logged)."""
    job = get_job(store, job_id)
    if job.kind != "sense":
        raise JobConflict(f"job {job.id} is an {job.kind} job; it has no occupancy map")
    files = JobFiles.of(settings.jobs_dir, job.id)
    return await asyncio.to_thread(_occupancy, files, job.id, job.attempts, iteration, axis)


def _log_bytes(files: JobFiles, job_id: str, attempt: int) -> bytes:
    """The readable part of the job's MCAP log (finished file, or a running attempt's
    checkpointed prefix)."""
    for _ in range(3):  # the running log may be renamed into place between two reads
        running = files.mcap_attempt(attempt)
        try:
            size = int(size_path(running).read_text())
            with open(running, "rb") as f:
                return f.read(size)
        except (FileNotFoundError, ValueError):
            pass
        try:
            return files.mcap.read_bytes()
        except FileNotFoundError:
            pass
    raise JobNotFound(f"job {job_id} has not logged an iteration yet")


def _occupancy(
    files: JobFiles, job_id: str, attempt: int, iteration: int | None, axis: str | None
) -> dict[str, Any]:
    import json

    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    data = _log_bytes(files, job_id, attempt)
    cloud: bytes | None = None
    found: tuple[int, bytes] | None = None
    channels: dict[int, str] = {}
    try:
        for record in StreamReader(io.BytesIO(data), skip_magic=False).records:
            if isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Message):
                topic = channels.get(record.channel_id)
                if topic == "/map/occupancy":
                    cloud = record.data
                elif topic == "/metrics" and cloud is not None:
                    it = int(json.loads(record.data).get("iteration", -1))
                    found = (it, cloud)
                    cloud = None
                    if iteration is not None and it == iteration:
                        break
    except (McapError, EOFError) as exc:  # a prefix ends mid-record only on a torn file
        if found is None:
            raise AnatomapError(f"job {job_id}: MCAP log unreadable ({exc})") from None
    if found is None:
        raise JobNotFound(f"job {job_id} has not logged an iteration yet")
    if iteration is not None and found[0] != iteration:
        raise JobNotFound(f"job {job_id} has no logged iteration {iteration}")
    pc = PointCloud()
    pc.ParseFromString(found[1])
    block = np.frombuffer(pc.data, dtype="<f4").reshape(-1, 4).astype(np.float64)
    return {"iteration": found[0], **project(block[:, :3] * 1e3, block[:, 3], axis)}


def project(points_mm: NDArray[np.float64], values: NDArray[np.float64], axis: str | None) -> Any:
    """Maximum of ``values`` over the lattice points sharing the other two coordinates.

    Returns ``{"axis", "lattice_mm", "u_mm", "v_mm", "u_axis", "v_axis", "max"}`` where
    ``max[j][i]`` is the projection at ``(u_mm[i], v_mm[j])`` (``None`` where no point)."""
    names = "xyz"
    if len(points_mm) == 0:
        return {"axis": axis or "z", "points": 0, "u_mm": [], "v_mm": [], "max": []}
    extent = points_mm.max(axis=0) - points_mm.min(axis=0)
    k = names.index(axis) if axis else int(np.argmin(extent))
    u_axis, v_axis = [i for i in range(3) if i != k]
    spacing = _spacing(points_mm)
    lo = points_mm.min(axis=0)
    iu = np.rint((points_mm[:, u_axis] - lo[u_axis]) / spacing).astype(np.int64)
    iv = np.rint((points_mm[:, v_axis] - lo[v_axis]) / spacing).astype(np.int64)
    grid = np.full((iv.max() + 1, iu.max() + 1), -np.inf)
    np.maximum.at(grid, (iv, iu), values)
    out = [[None if not np.isfinite(x) else round(float(x), 4) for x in row] for row in grid]
    return {
        "axis": names[k],
        "u_axis": names[u_axis],
        "v_axis": names[v_axis],
        "points": len(points_mm),
        "lattice_mm": round(spacing, 3),
        "u_mm": np.round(lo[u_axis] + spacing * np.arange(grid.shape[1]), 2).tolist(),
        "v_mm": np.round(lo[v_axis] + spacing * np.arange(grid.shape[0]), 2).tolist(),
        "max": out,
    }


def _spacing(points_mm: NDArray[np.float64]) -> float:
    """The lattice spacing: the smallest non-zero coordinate step on any axis."""
    steps = []
    for i in range(3):
        d = np.diff(np.unique(np.round(points_mm[:, i], 3)))
        d = d[d > 1e-3]
        if len(d):
            steps.append(float(d.min()))
    return min(steps) if steps else 1.0


@api.get("/reports")
async def list_reports(settings: SettingsDep) -> dict[str, Any]:
    """``report.html`` files under the data folder (paths relative to it), newest first."""
    return {"reports": await asyncio.to_thread(_find_reports, settings.data_dir)}


def _find_reports(root: Path) -> list[dict[str, Any]]:
    root = root.resolve()
    skip = {"jobs", "uploads", "scenarios"}
    found: list[dict[str, Any]] = []
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        depth = len(here.relative_to(root).parts)
        dirnames[:] = sorted(
            d for d in dirnames if not d.startswith(".") and not (depth == 0 and d in skip)
        )
        if depth >= REPORT_DEPTH:
            dirnames[:] = []
        if REPORT_NAME in filenames:
            path = here / REPORT_NAME
            stat = path.stat()
            found.append(
                {
                    "path": path.relative_to(root).as_posix(),
                    "bytes": stat.st_size,
                    "modified": stat.st_mtime,
                    "has_results": (here / "results.json").is_file(),
                }
            )
            if len(found) >= MAX_REPORTS:
                break
    found.sort(key=lambda r: -r["modified"])
    return found


@api.get("/reports/file")
def report_file(
    settings: SettingsDep, path: Annotated[str, Query(min_length=1, max_length=512)]
) -> FileResponse:
    """One report found by :func:`list_reports` (``path`` relative to the data folder)."""
    root = settings.data_dir.resolve()
    target = (root / path).resolve()
    inside = target.is_relative_to(root) and len(target.relative_to(root).parts) <= REPORT_DEPTH
    if not inside or target.name != REPORT_NAME or not target.is_file():
        raise UiNotFound(f"no report {path!r} in the data folder")
    return FileResponse(target, media_type="text/html", headers=_REPORT_HEADERS)
