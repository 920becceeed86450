"""The one place where errors become HTTP responses.

=====================================  ======
error                                  status
=====================================  ======
``ScenarioNotFound``, ``JobNotFound``  404
``JobConflict``                        409
``UploadTooLarge``                     413
``QueueFull``                          429
``Unauthorized``                       401
any other ``AnatomapError``            422
``RequestValidationError``             422
=====================================  ======

Every body is :class:`~anatomap.service.models.ErrorBody`: ``{"detail": "...", "error":
"ClassName"}``, and for request validation errors also ``errors`` (one entry per field:
``loc``, ``field`` such as ``map.hinges.0``, ``type``, ``msg``). ``detail`` reads like the
CLI's config errors: ``map.hinges.0: Input should be less than or equal to 64 (got 500)``.
Whatever the client sent (NaN, ±Infinity, lone surrogates, megabyte strings or keys) is
never echoed raw: short scalars are shown escaped, everything else is summarised.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from anatomap.planner.config import explain_error, section_model
from anatomap.planner.errors import AnatomapError, ScenarioNotFound
from anatomap.service.jobstore import QueueFull

__all__ = [
    "JobConflict",
    "JobNotFound",
    "Unauthorized",
    "UploadError",
    "UploadTooLarge",
    "install_error_handlers",
    "safe_text",
    "status_for",
    "validation_body",
]

#: Longest ``detail`` sent; errors beyond the first few are counted, not listed.
_MAX_DETAIL = 4000
_MAX_LISTED = 10
_MAX_ERRORS = 50
_MAX_KEY = 40


class JobNotFound(AnatomapError, LookupError):
    """No job with this id."""


class JobConflict(AnatomapError):
    """The request does not fit the job's state (e.g. cancelling a finished job)."""


class UploadTooLarge(AnatomapError):
    """The upload exceeds ``ANATOMAP_MAX_UPLOAD_BYTES``."""


class UploadError(AnatomapError, ValueError):
    """The upload is not a valid multipart volume + segmentation pair."""


class Unauthorized(AnatomapError):
    """Missing or wrong bearer token."""


_STATUS: tuple[tuple[type[AnatomapError], int], ...] = (
    (ScenarioNotFound, 404),
    (JobNotFound, 404),
    (JobConflict, 409),
    (UploadTooLarge, 413),
    (QueueFull, 429),
    (Unauthorized, 401),
)


def status_for(exc: AnatomapError) -> int:
    for klass, status in _STATUS:
        if isinstance(exc, klass):
            return status
    return 422


def safe_text(text: str, limit: int = _MAX_DETAIL) -> str:
    """``text`` as valid UTF-8 (lone surrogates escaped as ``\\udxxx``), cut to ``limit``."""
    text = text.encode("utf-8", "backslashreplace").decode("utf-8")
    return text if len(text) <= limit else text[: limit - 1] + "…"


async def _handle(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, AnatomapError)
    status = status_for(exc)
    headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
    if status == 429:
        headers = {"Retry-After": "1"}
    body: dict[str, Any] = {"detail": safe_text(str(exc)), "error": type(exc).__name__}
    field = getattr(exc, "field", None)
    if isinstance(field, str) and status == 422:
        parts: list[str | int] = ["body", *field.split(".")]
        body["errors"] = [
            {"loc": parts, "field": field, "type": "work_limit", "msg": safe_text(str(exc), 300)}
        ]
    return JSONResponse(body, status_code=status, headers=headers)


def _loc_part(part: Any) -> str | int:
    if isinstance(part, int) and not isinstance(part, bool):
        return part
    return safe_text(str(part), _MAX_KEY)


def _field(loc: list[str | int]) -> str:
    """``map.hinges.0`` for a body field, ``query.limit`` for a parameter."""
    parts = loc[1:] if loc[:1] == ["body"] and len(loc) > 1 else loc
    return ".".join(str(p) for p in parts) or "body"


def _body_model(request: Request | None) -> type[BaseModel] | None:
    route = request.scope.get("route") if request is not None else None
    field = getattr(route, "body_field", None)
    return section_model(getattr(getattr(field, "field_info", None), "annotation", None))


def validation_body(
    errors: list[dict[str, Any]], body_model: type[BaseModel] | None = None
) -> dict[str, Any]:
    """The 422 body for FastAPI's request validation errors, safe for any input."""
    entries, lines = [], []
    for err in errors[:_MAX_ERRORS]:
        loc = [_loc_part(p) for p in err.get("loc", ())]
        kind = str(err.get("type", "value_error"))
        if kind == "json_invalid":
            ctx = err.get("ctx") or {}
            where = f" at position {loc[1]}" if len(loc) > 1 else ""
            msg = f"not valid JSON: {safe_text(str(ctx.get('error', 'decode error')), 200)}{where}"
            loc, got = ["body"], ""
        else:
            path = loc[1:] if loc[:1] == ["body"] else []
            msg, got = explain_error(err, path, model=body_model, top="field")
            msg = safe_text(msg, 300)
        field = _field(loc)
        entries.append({"loc": loc, "field": field, "type": kind, "msg": msg})
        lines.append(f"{field}: {msg}{got}")
    detail = "; ".join(lines[:_MAX_LISTED])
    if len(errors) > _MAX_LISTED:
        detail += f"; and {len(errors) - _MAX_LISTED} more errors"
    return {
        "detail": safe_text(detail),
        "error": "RequestValidationError",
        "errors": entries,
    }


async def _handle_validation(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    return JSONResponse(validation_body(list(exc.errors()), _body_model(request)), 422)


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(AnatomapError, _handle)
    app.add_exception_handler(RequestValidationError, _handle_validation)
