"""Liveness and readiness, open without the API key so orchestrators and HEALTHCHECK can probe them."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel

from service.deps import PoolDep, StoreDep
from service.problems import NotReady, documented
from service.store import StorageError

router = APIRouter(tags=["health"])


class Liveness(BaseModel):
    status: str = "ok"


class Readiness(BaseModel):
    status: str
    storage: str
    workers_alive: int
    workers_configured: int


# HEAD is served but not documented: the document would need a second operation id per probe.
@router.head("/livez", include_in_schema=False)
@router.get("/livez", response_model=Liveness, operation_id="livez", summary="The process answers")
def livez() -> Liveness:
    return Liveness()


@router.head("/readyz", include_in_schema=False)
@router.get("/readyz", response_model=Readiness, operation_id="readyz", summary="Storage and workers are up",
            responses=documented(503))
def readyz(store: StoreDep, pool: PoolDep) -> Readiness:
    try:
        store.ping()
    except StorageError as error:
        raise NotReady("storage unavailable") from error  # the driver's text may name hosts or files: logged, not sent
    health = pool.health()
    if not health.ok:
        raise NotReady(f"{health.alive} of {health.configured} worker process(es) alive")
    return Readiness(status="ready", storage="ok", workers_alive=health.alive, workers_configured=health.configured)
