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
=====================================  ======
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from planner.errors import AnatomapError, ScenarioNotFound
from service.jobstore import QueueFull

__all__ = [
    "JobConflict",
    "JobNotFound",
    "Unauthorized",
    "UploadError",
    "UploadTooLarge",
    "install_error_handlers",
    "status_for",
]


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


async def _handle(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, AnatomapError)
    status = status_for(exc)
    headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
    if status == 429:
        headers = {"Retry-After": "1"}
    return JSONResponse(
        {"detail": str(exc), "error": type(exc).__name__}, status_code=status, headers=headers
    )


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(AnatomapError, _handle)
