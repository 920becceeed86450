"""Scenarios: list, inspect, download the surface mesh, upload a CT pair to ingest."""

from __future__ import annotations

import asyncio
import dataclasses
import shutil
from typing import Annotated, Any

from fastapi import APIRouter, Path, Request
from fastapi.responses import FileResponse

from anatomap.pipeline.validation import Plausibility
from anatomap.planner.errors import AnatomapError, ScenarioNotFound
from anatomap.planner.scenario import list_scenarios, scenario_dir, validate_scenario_id
from anatomap.service.deps import JobWriterDep, SettingsDep
from anatomap.service.errors import UploadError
from anatomap.service.jobs_service import enqueue, manifest_of, public_job
from anatomap.service.jobstore import JobStore
from anatomap.service.models import (
    INVALID_INPUT,
    SCENARIO_ID_PATTERN,
    JobPublic,
    Progress,
    ScenarioList,
    ScenarioPublic,
)
from anatomap.service.uploads import UploadedPair, receive_pair

router = APIRouter(prefix="/scenarios", tags=["scenarios"], responses=INVALID_INPUT)

ScenarioId = Annotated[str, Path(pattern=SCENARIO_ID_PATTERN, max_length=128)]

_UPLOAD_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["volume", "segmentation"],
                    "properties": {
                        "volume": {"type": "string", "format": "binary"},
                        "segmentation": {"type": "string", "format": "binary"},
                        "case_id": {"type": "string", "maxLength": 128},
                    },
                }
            }
        },
    }
}


def _public(manifest: dict[str, Any]) -> ScenarioPublic:
    return ScenarioPublic(
        id=manifest["id"],
        counts=manifest.get("counts", {}),
        tumors=manifest.get("tumors", []),
        anatomy_box_mm=manifest.get("anatomy_box_mm", []),
        has_surface=bool(manifest.get("has_surface")),
        meta=manifest.get("meta", {}),
    )


_FIRST = "$response.body#/scenarios/0/id"
_SCENARIO_LINKS = {
    "GetScenario": {"operationId": "get_scenario", "parameters": {"scenario_id": _FIRST}},
    "GetSurface": {"operationId": "get_surface", "parameters": {"scenario_id": _FIRST}},
    "CreateJob": {
        "operationId": "create_job",
        "requestBody": {"scenario_id": _FIRST, "method": "ours", "seed": 1},
    },
}


@router.get("", response_model=ScenarioList, responses={200: {"links": _SCENARIO_LINKS}})
def get_scenarios(settings: SettingsDep) -> ScenarioList:
    return ScenarioList(scenarios=[_public(m) for m in list_scenarios(settings.scenario_store)])


_404: dict[int | str, dict[str, Any]] = {404: {"description": "no such scenario"}}


@router.get("/{scenario_id}", response_model=ScenarioPublic, responses=_404)
def get_scenario(scenario_id: ScenarioId, settings: SettingsDep) -> ScenarioPublic:
    return _public(manifest_of(settings, scenario_id))


@router.get(
    "/{scenario_id}/surface.ply",
    response_class=FileResponse,
    responses={200: {"content": {"application/octet-stream": {}}}, **_404},
)
def get_surface(scenario_id: ScenarioId, settings: SettingsDep) -> FileResponse:
    manifest_of(settings, scenario_id)
    directory = scenario_dir(settings.scenario_store, scenario_id)
    path = directory / "surface.ply"
    if not path.is_file():
        raise ScenarioNotFound(f"scenario {scenario_id!r} has no surface mesh")
    return FileResponse(path, media_type="application/octet-stream", filename="surface.ply")


@router.post(
    "",
    status_code=202,
    response_model=JobPublic,
    openapi_extra=_UPLOAD_BODY,
    responses={
        202: {
            "links": {
                "GetJob": {
                    "operationId": "read_job",
                    "parameters": {"job_id": "$response.body#/id"},
                }
            }
        },
        413: {"description": "upload too large"},
        422: {"description": "not a multipart NIfTI pair, or the pipeline rejects a header"},
        429: {"description": "queue full"},
    },
)
async def upload_scenario(
    request: Request, settings: SettingsDep, writer: JobWriterDep
) -> JobPublic:
    """Upload a volume + segmentation NIfTI pair (fields ``volume``, ``segmentation``,
    optional ``case_id``); 202 with the ingestion job. The headers are checked before the
    job is queued (422 with the pipeline's message); the conversion runs in a worker."""
    job_id = JobStore.new_id()
    pair = await receive_pair(
        request, settings.uploads_dir / job_id, max_bytes=settings.max_upload_bytes
    )
    try:
        case_id = pair.fields.get("case_id") or None
        if case_id is not None:
            validate_scenario_id(case_id)
        limits = settings.plausibility()
        await asyncio.to_thread(_check_headers, pair, limits)
        params = {
            "plausibility": dataclasses.asdict(limits),
            "upload_dir": str(pair.dir),
            "volume_name": str(pair.files["volume"].relative_to(pair.dir)),
            "segmentation_name": str(pair.files["segmentation"].relative_to(pair.dir)),
            "filenames": pair.filenames,
            "case_id": case_id,
        }
    except BaseException:
        shutil.rmtree(pair.dir, ignore_errors=True)
        raise
    job = await enqueue(settings, writer, job_id, "ingest", params, cleanup=pair.dir)
    return public_job(settings, job, progress=Progress())


def _check_headers(pair: UploadedPair, limits: Plausibility) -> None:
    """The pipeline's cheap header checks (and the plausibility of the header: slices,
    data type); its message names the client's file."""
    from anatomap.pipeline.validation import check_image, check_plausible_header

    for name, path in pair.files.items():
        try:
            img = check_image(path)
            check_plausible_header(path, img, limits)
        except AnatomapError as exc:
            raise UploadError(str(exc).replace(str(path), pair.filenames[name])) from exc
