"""A job's MCAP log, written by the worker while the episode runs; opens in Foxglove's 3D
panel.

Channels (all in the one frame ``world``: the scenario's RAS+ frame, in **metres**):

==================  ===========================  ==========================================
topic               schema                       content
==================  ===========================  ==========================================
``/scene/liver``    ``foxglove.SceneUpdate``     organ surface mesh (entity ``liver``), once
``/scene/tumors``   ``foxglove.SceneUpdate``     ground-truth tumor points (entity
                                                 ``tumors``), once
``/scene/path``     ``foxglove.SceneUpdate``     sensing path so far (entity
                                                 ``sensing_path``), each iteration
``/probe/pose``     ``foxglove.PoseInFrame``     probe pose (+x along the sensor axis), each
                                                 iteration
``/map/occupancy``  ``foxglove.PointCloud``      occupancy mean on the query lattice
``/map/ei``         ``foxglove.PointCloud``      expected improvement on the query lattice
``/map/prior``      ``foxglove.PointCloud``      the CT prior's tumor probability on the
                                                 lattice points it covers, once (jobs with
                                                 ``prior.source = ct`` only)
``/map/ct_lesions`` ``foxglove.PointCloud``     where a CT lesion not yet found could be:
                                                 the lesion register's probability on the
                                                 lattice points it covers, each iteration
                                                 (empty once all are found or ruled out)
``/sensor/readings`` ``foxglove.PointCloud``     the iteration's readings: per lattice point
                                                 seen, the mean P(tumor | reading) of its
                                                 looks (noisy sensor: 0 < value < 1)
``/metrics``        ``anatomap.IterationMetrics``  the iteration record (JSON)
==================  ===========================  ==========================================

After every iteration the writer closes its chunk, flushes it to the kernel (no fsync:
a crashed job's next attempt rewrites its log; the finished log is fsync'd on close)
and records the byte length of the file in a ``<log>.size`` sidecar: a reader of a
running job's log takes exactly that many bytes, which always end on a record boundary.
:meth:`McapLog.close` writes the summary section (chunk and message indexes), so a
finished log is a whole indexed file.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import IO, Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set
from numpy.typing import NDArray

from anatomap.planner.scenario import Scenario, grid_faces

__all__ = ["FRAME", "MCAP", "TOPICS", "McapLog", "quaternion_x_to", "size_path"]

MCAP = "log.mcap"
FRAME = "world"
MM = 1e-3  # metres per millimetre

TOPICS: dict[str, str] = {
    "/scene/liver": "foxglove.SceneUpdate",
    "/scene/tumors": "foxglove.SceneUpdate",
    "/scene/path": "foxglove.SceneUpdate",
    "/probe/pose": "foxglove.PoseInFrame",
    "/map/occupancy": "foxglove.PointCloud",
    "/map/ei": "foxglove.PointCloud",
    "/map/prior": "foxglove.PointCloud",
    "/map/ct_lesions": "foxglove.PointCloud",
    "/sensor/readings": "foxglove.PointCloud",
    "/metrics": "anatomap.IterationMetrics",
}

_METRICS_SCHEMA = {
    "title": "anatomap.IterationMetrics",
    "type": "object",
    "properties": {
        "iteration": {"type": "integer"},
        "arc_length_mm": {"type": "number"},
        "detection_fraction": {"type": "number"},
        "max_ei": {"type": "number"},
        "goal_vertex": {"type": "integer"},
    },
}


def size_path(mcap_path: Path) -> Path:
    """The sidecar holding the readable length of a log being written."""
    return mcap_path.with_name(mcap_path.name + ".size")


def quaternion_x_to(direction: NDArray[np.float64]) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) rotating +x onto ``direction`` (any non-zero 3-vector)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    x = np.array([1.0, 0.0, 0.0])
    dot = float(np.dot(x, d))
    if dot < -1.0 + 1e-12:
        return (0.0, 0.0, 1.0, 0.0)  # half turn about z
    axis = np.cross(x, d)
    w = 1.0 + dot
    q = np.array([axis[0], axis[1], axis[2], w])
    q /= np.linalg.norm(q)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _points(positions_mm: NDArray[np.float64]) -> list[Point3]:
    return [Point3(x=p[0], y=p[1], z=p[2]) for p in np.asarray(positions_mm) * MM]


class McapLog:
    """Writer of one job's log at ``path``; call :meth:`start`, then :meth:`iteration`
    once per planning iteration, then :meth:`close`."""

    def __init__(self, path: Path, *, chunk_size: int = 4 * 1024 * 1024) -> None:
        self.path = path
        self._stream: IO[bytes] = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="anatomap")
        self._channels: dict[str, int] = {}
        for topic, schema in TOPICS.items():
            if schema.startswith("foxglove."):
                cls = _PROTO[schema]
                schema_id = self._writer.register_schema(
                    name=schema,
                    encoding="protobuf",
                    data=build_file_descriptor_set(cls).SerializeToString(),
                )
                encoding = "protobuf"
            else:
                schema_id = self._writer.register_schema(
                    name=schema, encoding="jsonschema", data=json.dumps(_METRICS_SCHEMA).encode()
                )
                encoding = "json"
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=encoding, schema_id=schema_id
            )
        self._closed = False

    # ------------------------------------------------------------------ writing

    def _write(self, topic: str, payload: bytes, t_ns: int) -> None:
        self._writer.add_message(
            channel_id=self._channels[topic], log_time=t_ns, data=payload, publish_time=t_ns
        )

    def _entity(self, entity_id: str, t_ns: int) -> SceneEntity:
        entity = SceneEntity(id=entity_id, frame_id=FRAME)
        entity.timestamp.FromNanoseconds(t_ns)
        return entity

    def start(self, scenario: Scenario, metadata: dict[str, str]) -> None:
        """The static scene: liver surface and ground-truth tumors."""
        t_ns = time.time_ns()
        self._writer.add_metadata("anatomap.job", metadata)
        if scenario.surface is not None:
            vertices, faces = scenario.surface.vertices_mm, scenario.surface.faces
        else:
            vertices = scenario.workspace.positions_mm
            faces = grid_faces(scenario.workspace.grid_ij)
        liver = self._entity("liver", t_ns)
        liver.triangles.append(
            TriangleListPrimitive(
                pose=Pose(),
                points=_points(vertices),
                color=Color(r=0.65, g=0.3, b=0.25, a=0.6),
                indices=[int(i) for i in np.asarray(faces).ravel()],
            )
        )
        self._write("/scene/liver", SceneUpdate(entities=[liver]).SerializeToString(), t_ns)
        tumors = self._entity("tumors", t_ns)
        for k, tumor in enumerate(scenario.tumors):
            tumors.metadata.add(key=f"tumor_{k}_volume_mm3", value=f"{tumor.volume_mm3:.1f}")
            for p in tumor.points_mm * MM:
                sphere = tumors.spheres.add(color=Color(r=1.0, g=0.85, b=0.1, a=0.9))
                sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z = p
                sphere.pose.orientation.w = 1.0
                sphere.size.x = sphere.size.y = sphere.size.z = 0.0015
        self._write("/scene/tumors", SceneUpdate(entities=[tumors]).SerializeToString(), t_ns)
        self.checkpoint()

    def prior(self, points_mm: NDArray[np.float64], probability: NDArray[np.float64]) -> None:
        """The CT prior (its tumor probability) on the lattice points it covers."""
        t_ns = time.time_ns()
        keep = np.asarray(probability) > 0
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)[keep]
        cloud = self._cloud(pts, np.asarray(probability)[keep], "prior", t_ns)
        self._write("/map/prior", cloud, t_ns)
        self.checkpoint()

    def iteration(self, view: Any) -> None:
        """Log one planning iteration from the planner's ``IterationView``."""
        t_ns = time.time_ns()
        record = view.record
        path = self._entity("sensing_path", t_ns)
        path.lines.append(
            LinePrimitive(
                type=LinePrimitive.LINE_STRIP,
                pose=Pose(),
                thickness=0.002,
                points=_points(np.asarray(view.path_positions_mm).reshape(-1, 3)),
                color=Color(r=0.1, g=0.6, b=1.0, a=1.0),
            )
        )
        self._write("/scene/path", SceneUpdate(entities=[path]).SerializeToString(), t_ns)
        pose = PoseInFrame(frame_id=FRAME)
        pose.timestamp.FromNanoseconds(t_ns)
        position = np.asarray(view.probe_position_mm, dtype=np.float64) * MM
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = position
        q = quaternion_x_to(np.asarray(view.probe_normal, dtype=np.float64))
        o = pose.pose.orientation
        o.x, o.y, o.z, o.w = q
        self._write("/probe/pose", pose.SerializeToString(), t_ns)
        points = np.asarray(view.query_points_mm, dtype=np.float64).reshape(-1, 3)
        self._write("/map/occupancy", self._cloud(points, view.occupancy, "occupancy", t_ns), t_ns)
        self._write("/map/ei", self._cloud(points, view.ei, "ei", t_ns), t_ns)
        lesions = getattr(view, "ct_lesion_probability", None)
        if lesions is not None:
            keep = np.asarray(lesions) > 0
            cloud = self._cloud(points[keep], np.asarray(lesions)[keep], "ct_lesion", t_ns)
            self._write("/map/ct_lesions", cloud, t_ns)
        readings = getattr(view, "readings", None)
        if readings is not None and len(readings):
            where = np.asarray(view.readings_points_mm, dtype=np.float64).reshape(-1, 3)
            cloud = self._cloud(where, readings, "reading", t_ns)
            self._write("/sensor/readings", cloud, t_ns)
        metrics = _jsonable(record)
        self._write("/metrics", json.dumps(metrics).encode(), t_ns)
        self.checkpoint()

    @staticmethod
    def _cloud(points_mm: NDArray[np.float64], values: Any, name: str, t_ns: int) -> bytes:
        f32 = PackedElementField.FLOAT32
        cloud = PointCloud(
            frame_id=FRAME,
            point_stride=16,
            fields=[
                PackedElementField(name="x", offset=0, type=f32),
                PackedElementField(name="y", offset=4, type=f32),
                PackedElementField(name="z", offset=8, type=f32),
                PackedElementField(name=name, offset=12, type=f32),
            ],
        )
        cloud.timestamp.FromNanoseconds(t_ns)
        cloud.pose.orientation.w = 1.0
        block = np.column_stack([points_mm * MM, np.asarray(values, dtype=np.float64).ravel()])
        cloud.data = block.astype("<f4").tobytes()
        return cloud.SerializeToString()

    def checkpoint(self) -> None:
        """Close the open chunk, flush it to the kernel, and publish the readable length
        (readers on this machine see the flushed bytes; no fsync: a running job's log
        is rewritten by its next attempt after a crash, so only :meth:`close` syncs)."""
        self._writer.flush()
        self._stream.flush()
        size = self._stream.tell()
        tmp = self.path.with_name(self.path.name + ".size.tmp")
        tmp.write_text(str(size))
        os.replace(tmp, size_path(self.path))

    def close(self) -> None:
        """Write the summary section and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        self._stream.close()
        size_path(self.path).unlink(missing_ok=True)


def _jsonable(record: Any) -> dict[str, Any]:
    data = dataclasses.asdict(record) if _is_instance(record) else dict(record)
    return json.loads(json.dumps(data, default=_default))


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")


_PROTO: dict[str, Any] = {
    "foxglove.SceneUpdate": SceneUpdate,
    "foxglove.PoseInFrame": PoseInFrame,
    "foxglove.PointCloud": PointCloud,
}


def _is_instance(obj: Any) -> bool:
    return dataclasses.is_dataclass(obj) and not isinstance(obj, type)
