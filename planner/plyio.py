"""Minimal binary PLY for triangle meshes (what 3D Slicer and MeshLab open).

The planner stays free of mesh libraries: it only needs to store and reload the organ
surface. Vertices are written as float32 ``x y z`` (mm), faces as ``uchar`` count plus
``int32`` indices.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from planner.errors import ScenarioError

__all__ = ["read_ply", "write_ply"]


def write_ply(
    path: str | os.PathLike[str], vertices: NDArray[np.floating], faces: NDArray[np.integer]
) -> None:
    """Write a binary little-endian PLY with ``vertices`` (V, 3) and ``faces`` (F, 3)."""
    v = np.ascontiguousarray(vertices, dtype="<f4").reshape(-1, 3)
    f = np.ascontiguousarray(faces, dtype="<i4").reshape(-1, 3)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment anatomap surface, world RAS+ mm\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    rec = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    rec["n"] = 3
    rec["idx"] = f
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(v.tobytes())
        fh.write(rec.tobytes())
        fh.flush()
        os.fsync(fh.fileno())


def read_ply(path: str | os.PathLike[str]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Read a PLY written by :func:`write_ply` (binary little-endian, triangles)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read ({exc})") from exc
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ScenarioError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ScenarioError(f"{path}: only binary little-endian PLY is supported")
    nv = nf = 0
    for line in header:
        if line.startswith("element vertex"):
            nv = int(line.split()[-1])
        elif line.startswith("element face"):
            nf = int(line.split()[-1])
    body = data[end + len(b"end_header\n") :]
    vbytes = nv * 12
    rec = np.dtype([("n", "u1"), ("idx", "<i4", (3,))])
    if len(body) < vbytes + nf * rec.itemsize:
        raise ScenarioError(f"{path}: truncated PLY ({len(body)} bytes of body)")
    v = np.frombuffer(body[:vbytes], dtype="<f4").reshape(nv, 3).astype(np.float64)
    r = np.frombuffer(body[vbytes : vbytes + nf * rec.itemsize], dtype=rec)
    if nf and np.any(r["n"] != 3):
        raise ScenarioError(f"{path}: only triangle faces are supported")
    return v, r["idx"].astype(np.int64)
