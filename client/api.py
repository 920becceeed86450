"""A typed HTTP client of the anatomap REST API (jobs and planning sessions), on httpx.

Retries: a request that fails in transport (connection refused or reset, a timeout) or
gets 502/503/504 is sent again, with exponential back-off, up to ``retries`` times. An
observation keeps its sequence number across the retries, so the server applies it once
however many times it arrives; creating a session is retried only when the request
cannot have reached the server (connection refused).
"""

from __future__ import annotations

import io
import json
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import httpx

__all__ = ["AnatomapClient", "ApiError", "Segment", "Session", "Step"]

_RETRY_STATUS = frozenset({502, 503, 504})


class ApiError(Exception):
    """The server refused a request: ``status``, its ``detail`` and per-field ``errors``."""

    def __init__(self, status: int, detail: str, error: str = "", errors: Any = None) -> None:
        super().__init__(f"{status} {error}: {detail}" if error else f"{status}: {detail}")
        self.status = status
        self.detail = detail
        self.error = error
        self.errors = errors or []

    @property
    def fields(self) -> list[str]:
        """The fields the server named (``poses.0.points_mm.3``)."""
        return [str(e.get("field")) for e in self.errors if isinstance(e, dict)]


@dataclass(frozen=True)
class Segment:
    """The next path: vertex ids (the probe's vertex first) and the sensing poses along
    it — positions in mm and metres, unit sensor axes — ``steps[e]`` poses per edge."""

    iteration: int
    goal: int
    vertices: list[int]
    steps: list[int]
    positions_mm: list[list[float]]
    positions_m: list[list[float]]
    axes: list[list[float]]
    vertex_positions_mm: list[list[float]]
    vertex_positions_m: list[list[float]]

    @classmethod
    def of(cls, doc: dict[str, Any] | None) -> Segment | None:
        return None if doc is None else cls(**doc)

    @property
    def n_poses(self) -> int:
        return len(self.positions_mm)


@dataclass(frozen=True)
class Step:
    """The answer to an observation (or to creating the session)."""

    seq: int | None
    segment: Segment | None
    summary: dict[str, Any]
    done: bool
    stop_reason: str
    ignored_points: int = 0

    @classmethod
    def of(cls, doc: dict[str, Any]) -> Step:
        return cls(
            seq=doc.get("seq"),
            segment=Segment.of(doc.get("segment")),
            summary=dict(doc.get("summary") or {}),
            done=bool(doc.get("done")),
            stop_reason=str(doc.get("stop_reason", "")),
            ignored_points=int(doc.get("ignored_points", 0)),
        )


def reading(
    points_mm: Sequence[Sequence[float]] = (),
    labels: Sequence[bool] | None = None,
    probabilities: Sequence[float] | None = None,
    *,
    lattice_ids: Sequence[int] | None = None,
) -> dict[str, Any]:
    """One pose's reading as the API takes it: world points (mm) or, compactly, their
    query-lattice ids, each with a label or a tumor probability."""
    out: dict[str, Any] = {}
    if lattice_ids is not None:
        out["lattice_ids"] = [int(i) for i in lattice_ids]
    else:
        out["points_mm"] = [[float(x) for x in p] for p in points_mm]
    if labels is not None:
        out["labels"] = [bool(b) for b in labels]
    if probabilities is not None:
        out["probabilities"] = [float(p) for p in probabilities]
    return out


class AnatomapClient:
    """``AnatomapClient("http://127.0.0.1:8000", token="...")``; a context manager."""

    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        timeout_s: float = 60.0,
        retries: int = 5,
        backoff_s: float = 0.2,
        max_backoff_s: float = 2.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(
            base_url=url.rstrip("/"), headers=headers, timeout=timeout_s, transport=transport
        )
        self.retries = retries
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        #: Server-side time of the last answer (ms, from ``Server-Timing``), or None.
        self.last_server_ms: float | None = None
        #: The session process's time on the last session request (ms), or None.
        self.last_process_ms: float | None = None
        #: Its parts for an observation (``parse``, ``check``, ``step``, ``plan``,
        #: ``answer``, ``log``: ms, the ``X-Session-Timing`` header).
        self.last_parts_ms: dict[str, float] = {}

    def __enter__(self) -> AnatomapClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    # ------------------------------------------------------------------ transport

    def request(
        self, method: str, path: str, *, idempotent: bool = True, **kw: Any
    ) -> httpx.Response:
        """Send, retrying transport failures and 502/503/504 (non-idempotent requests
        only when they cannot have arrived); raise :class:`ApiError` on an error status."""
        delay = self.backoff_s
        for attempt in range(self.retries + 1):
            last = attempt == self.retries
            try:
                resp = self.http.request(method, path, **kw)
            except httpx.ConnectError:
                if last:
                    raise
            except httpx.TransportError:
                if last or not idempotent:
                    raise
            else:
                if resp.status_code in _RETRY_STATUS and idempotent and not last:
                    pass
                else:
                    self.last_server_ms = _server_ms(resp)
                    process = resp.headers.get("x-session-process-ms")
                    self.last_process_ms = _float(process) if process else None
                    self.last_parts_ms = _parts(resp.headers.get("x-session-timing", ""))
                    if resp.status_code >= 400:
                        raise _error(resp)
                    return resp
            time.sleep(delay)
            delay = min(self.max_backoff_s, delay * 2)
        raise AssertionError("unreachable")

    def _json(self, method: str, path: str, **kw: Any) -> Any:
        return self.request(method, path, **kw).json()

    # ------------------------------------------------------------------ jobs

    def submit_job(
        self,
        scenario_id: str,
        method: str = "ours",
        *,
        seed: int = 0,
        start_vertex: int | None = None,
        config: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """``POST /jobs`` (config sections as in results.json); the job (202)."""
        body: dict[str, Any] = {"scenario_id": scenario_id, "method": method, "seed": seed}
        if start_vertex is not None:
            body["start_vertex"] = start_vertex
        body.update(config or {})
        out: dict[str, Any] = self._json("POST", "/jobs", json=body, idempotent=False)
        return out

    def job(self, job_id: str) -> dict[str, Any]:
        out: dict[str, Any] = self._json("GET", f"/jobs/{job_id}")
        return out

    def jobs(self, state: str | None = None, limit: int = 100) -> list[dict[str, Any]]:
        params: dict[str, Any] = {"limit": limit}
        if state:
            params["state"] = state
        return list(self._json("GET", "/jobs", params=params)["jobs"])

    def cancel_job(self, job_id: str) -> dict[str, Any]:
        out: dict[str, Any] = self._json("DELETE", f"/jobs/{job_id}")
        return out

    def job_result(self, job_id: str) -> dict[str, Any]:
        out: dict[str, Any] = self._json("GET", f"/jobs/{job_id}/result")
        return out

    def job_log(self, job_id: str) -> bytes:
        return self.request("GET", f"/jobs/{job_id}/log.mcap").content

    def wait_job(
        self, job_id: str, timeout_s: float = 600.0, poll_s: float = 0.2
    ) -> dict[str, Any]:
        """Poll until the job is finished (succeeded, failed or cancelled)."""
        deadline = time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if job["state"] in ("succeeded", "failed", "cancelled"):
                return job
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} is still {job['state']} after {timeout_s} s")
            time.sleep(poll_s)

    def job_events(self, job_id: str, last_event_id: str | None = None) -> Iterator[dict[str, Any]]:
        """The job's Server-Sent Events (``{"id", "event", "data"}``) until its stream ends."""
        return self.events(f"/jobs/{job_id}/events", last_event_id)

    def events(self, path: str, last_event_id: str | None = None) -> Iterator[dict[str, Any]]:
        headers = {"Last-Event-ID": last_event_id} if last_event_id is not None else {}
        with self.http.stream("GET", path, headers=headers, timeout=None) as resp:
            if resp.status_code >= 400:
                resp.read()
                raise _error(resp)
            event: dict[str, Any] = {}
            data: list[str] = []
            for line in resp.iter_lines():
                if line == "":
                    if data:
                        event["data"] = json.loads("\n".join(data))
                        yield event
                    event, data = {}, []
                elif not line.startswith(":"):
                    name, _, value = line.partition(":")
                    value = value[1:] if value.startswith(" ") else value
                    if name == "data":
                        data.append(value)
                    else:
                        event[name] = value

    # ------------------------------------------------------------------ sessions

    def create_session(
        self,
        scenario_id: str | None = None,
        *,
        method: str = "ours",
        seed: int = 0,
        start_vertex: int | None = None,
        start_position_mm: Sequence[float] | None = None,
        start_reading: dict[str, Any] | None = None,
        config: dict[str, Any] | None = None,
        workspace: dict[str, Any] | None = None,
        anatomy_box_mm: Sequence[Sequence[float]] | None = None,
    ) -> Session:
        """``POST /sessions``: a session on a stored scenario, or on an inline
        ``workspace`` (positions_mm, normals, edges) with ``anatomy_box_mm``."""
        body: dict[str, Any] = {"method": method, "seed": seed}
        for key, value in (
            ("scenario_id", scenario_id),
            ("start_vertex", start_vertex),
            ("start_position_mm", start_position_mm),
            ("start_reading", start_reading),
            ("config", config),
            ("workspace", workspace),
            ("anatomy_box_mm", anatomy_box_mm),
        ):
            if value is not None:
                body[key] = value
        doc = self._json("POST", "/sessions", json=body, idempotent=False)
        return Session(self, str(doc["id"]), Step.of(doc), next_seq=0)

    def session(self, session_id: str) -> Session:
        """Attach to an existing session (its state now; ``seq`` continues after the last)."""
        doc = self._json("GET", f"/sessions/{session_id}")
        last = doc.get("last_seq")
        return Session(self, session_id, Step.of(doc), next_seq=0 if last is None else last + 1)


@dataclass
class Session:
    """A planning session: :meth:`observe` what was sensed along :attr:`segment`."""

    client: AnatomapClient
    id: str
    step: Step
    next_seq: int = 0
    history: list[Step] = field(default_factory=list)

    @property
    def segment(self) -> Segment | None:
        return self.step.segment

    @property
    def done(self) -> bool:
        return self.step.done

    def observe(
        self,
        poses: Sequence[dict[str, Any]] = (),
        *,
        deviation: dict[str, Any] | None = None,
        simulate: bool = False,
    ) -> Step:
        """Report the visited poses (each ``{"points_mm", "labels" | "probabilities"}``
        in the order of the segment's poses; ``index`` is added), a ``deviation``
        (``{"position_mm": [...]}`` plus an optional reading), or ``simulate=True``. The
        sequence number is assigned once and reused by every retry."""
        body: dict[str, Any] = {"seq": self.next_seq}
        if self.segment is not None:
            body["segment"] = self.segment.iteration
        if simulate:
            body["simulate"] = True
        else:
            body["poses"] = [{**p, "index": k} for k, p in enumerate(poses)]
            if deviation is not None:
                body["deviation"] = deviation
        raw = json.dumps(body, separators=(",", ":"), allow_nan=True).encode()
        resp = self.client.request(
            "POST",
            f"/sessions/{self.id}/observations",
            content=raw,
            headers={"Content-Type": "application/json"},
        )
        self.next_seq += 1
        self.step = Step.of(resp.json())
        self.history.append(self.step)
        return self.step

    def simulate(self) -> Step:
        return self.observe(simulate=True)

    def state(self) -> dict[str, Any]:
        out: dict[str, Any] = self.client._json("GET", f"/sessions/{self.id}")
        return out

    def map(self, *, npz: bool = False) -> Any:
        """The map on the query lattice: a dict (JSON), or with ``npz=True`` a dict of
        numpy arrays (needs numpy)."""
        if not npz:
            return self.client._json("GET", f"/sessions/{self.id}/map")
        import numpy as np

        resp = self.client.request(
            "GET", f"/sessions/{self.id}/map", headers={"Accept": "application/x-npz"}
        )
        with np.load(io.BytesIO(resp.content)) as z:
            return {k: z[k] for k in z.files}

    def result(self) -> dict[str, Any]:
        """The trial record (results.json trial format) once the session is done."""
        out: dict[str, Any] = self.client._json("GET", f"/sessions/{self.id}/result")
        return out

    def events(self, last_event_id: str | None = None) -> Iterator[dict[str, Any]]:
        return self.client.events(f"/sessions/{self.id}/events", last_event_id)

    def log(self) -> bytes:
        return self.client.request("GET", f"/sessions/{self.id}/log.mcap").content

    def delete(self) -> None:
        self.client.request("DELETE", f"/sessions/{self.id}")


def _parts(header: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for part in header.split(","):
        name, _, rest = part.strip().partition(";")
        value = _float(rest[4:]) if rest.startswith("dur=") else None
        if name and value is not None:
            out[name] = value
    return out


def _float(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def _server_ms(resp: httpx.Response) -> float | None:
    timing = resp.headers.get("server-timing", "")
    for part in timing.split(","):
        name, _, rest = part.strip().partition(";")
        if name == "app" and rest.startswith("dur="):
            try:
                return float(rest[4:])
            except ValueError:
                return None
    return None


def _error(resp: httpx.Response) -> ApiError:
    try:
        doc = resp.json()
    except ValueError:
        return ApiError(resp.status_code, resp.text[:500])
    if not isinstance(doc, dict):
        return ApiError(resp.status_code, str(doc)[:500])
    return ApiError(
        resp.status_code,
        str(doc.get("detail", "")),
        str(doc.get("error", "")),
        doc.get("errors"),
    )
