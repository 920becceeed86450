"""``GET /health``: liveness plus queue figures; never requires a token."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from fastapi import APIRouter

from anatomap.service.deps import DispatcherDep, JobStoreDep, SettingsDep
from anatomap.service.models import Health

router = APIRouter(tags=["health"])


def _version() -> str:
    try:
        return version("anatomap")
    except PackageNotFoundError:
        return "0+unknown"


@router.get("/health", response_model=Health)
def health(settings: SettingsDep, store: JobStoreDep, dispatcher: DispatcherDep) -> Health:
    return Health(
        version=_version(),
        queued=store.count("queued"),
        running=dispatcher.running,
        executor=f"dask:{settings.scheduler}" if settings.scheduler else "process-pool",
    )
