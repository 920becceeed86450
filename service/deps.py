"""Dependencies the routes declare by type (``SettingsDep``, ``JobStoreDep``, ...).

The objects live on ``app.state``, put there by :func:`anatomap.service.app.create_app`; nothing
is built at import time.

They are ``async def`` although they await nothing: FastAPI runs a plain ``def``
dependency in its thread pool, and a request with four of them paid four thread hand-offs
(most of a job submission's server time under load) for what is an attribute read.
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from anatomap.service.dispatcher import Dispatcher
from anatomap.service.errors import Unauthorized
from anatomap.service.jobstore import JobStore
from anatomap.service.jobwriter import JobWriter
from anatomap.service.settings import Settings

__all__ = ["DispatcherDep", "JobStoreDep", "JobWriterDep", "SettingsDep", "require_token"]


async def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


async def get_job_store(request: Request) -> JobStore:
    store: JobStore = request.app.state.job_store
    return store


async def get_dispatcher(request: Request) -> Dispatcher:
    dispatcher: Dispatcher = request.app.state.dispatcher
    return dispatcher


async def get_job_writer(request: Request) -> JobWriter:
    writer: JobWriter = request.app.state.job_writer
    return writer


SettingsDep = Annotated[Settings, Depends(get_settings)]
JobStoreDep = Annotated[JobStore, Depends(get_job_store)]
DispatcherDep = Annotated[Dispatcher, Depends(get_dispatcher)]
JobWriterDep = Annotated[JobWriter, Depends(get_job_writer)]

_bearer = HTTPBearer(auto_error=False, description="One of ANATOMAP_API_TOKENS, when set.")


async def require_token(
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """Pass when no tokens are configured or the bearer token matches one of them.

    Every configured token is compared (``hmac.compare_digest``), so the time taken does
    not reveal which one, or how much of one, matched.
    """
    tokens = settings.tokens
    if not tokens:
        return
    given = credentials.credentials.encode() if credentials is not None else b""
    ok = False
    for token in tokens:
        ok |= hmac.compare_digest(given, token.encode())
    if not ok:
        raise Unauthorized("a valid bearer token is required (Authorization: Bearer <token>)")
