"""The app factory: settings in, a FastAPI app with its store, worker pool, metrics and routes out."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.utils import get_openapi
from fastapi_offline import FastAPIOffline
from pydantic.json_schema import models_json_schema
from starlette.middleware.trustedhost import TrustedHostMiddleware

from schemas import LearnRequest, Problem, Scenario
from schemas.experiment import ExperimentResult, GeneralizeExperiment, NoiseExperiment, ThreeDExperiment, VelocityExperiment
from service.api.routes import experiments, exports, health, jobs, metrics
from service.logs import RequestLog
from service.metrics import Metrics
from service.problems import EVERY_OPERATION, documented
from service.problems import install as install_problem_handler
from service.recorder import Recorder
from service.settings import Settings, get_settings
from service.store import JobStore
from service.version import package_version
from service.workers import JobRunner, WorkerPool

# Components the routes refer to by $ref although FastAPI does not see them as parameters:
# bodies validated by hand (to pass limits as context) and problem documents.
_EXTRA_SCHEMAS = (Scenario, LearnRequest, Problem, NoiseExperiment, VelocityExperiment, GeneralizeExperiment, ThreeDExperiment,
                  ExperimentResult)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    store = JobStore(settings.store_url, synchronous=settings.sqlite_synchronous)
    registry = Metrics(store)
    pool: JobRunner
    if settings.broker_url is not None:
        from service.queue.dispatcher import CeleryDispatcher  # Celery is imported only when configured

        pool = CeleryDispatcher(settings, store, registry)
    else:
        pool = WorkerPool(settings, store, registry)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        pool.start()
        try:
            yield
        finally:
            pool.stop()

    # Swagger UI and ReDoc from the package's own assets (/static-offline-docs), not a CDN: /docs works offline.
    app = FastAPIOffline(
        title="Keepout",
        version=package_version(),
        summary="Collision-free game-theoretic spacecraft trajectories, and learning their safety parameters.",
        lifespan=lifespan,
        # Every operation documents the same problem responses, whether or not it can answer
        # each of them (a probe never answers 401); routes add their own (202, 503) on top.
        responses=documented(*EVERY_OPERATION),
    )
    app.state.settings, app.state.store, app.state.pool, app.state.metrics = settings, store, pool, registry
    app.state.recorder = Recorder(settings.recordings_dir, timeout_s=settings.recording_timeout_s)
    install_problem_handler(app)
    # A page in a browser must not reach a local server by a rebound DNS name, nor read its answers.
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=settings.trusted_hosts)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET", "POST", "DELETE"],
                           allow_headers=["Authorization", "X-API-Key", "Content-Type", "Idempotency-Key"])
    app.add_middleware(RequestLog)  # outermost: also logs what the host check and CORS refuse
    for module in (jobs, experiments, exports, health, metrics):
        app.include_router(module.router)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]  # FastAPI's documented way to extend it
    return app


# Either header carries the key (service.deps.require_api_key): each scheme alone satisfies an operation.
_SECURITY_SCHEMES = {
    "bearer": {"type": "http", "scheme": "bearer", "description": "Authorization: Bearer <KEEPOUT_API_KEY>"},
    "apiKey": {"type": "apiKey", "in": "header", "name": "X-API-Key", "description": "X-API-Key: <KEEPOUT_API_KEY>"},
}


def _state_configured_limits(schemas: dict, settings: Settings) -> None:
    """The size limits this server enforces (KEEPOUT_MAX_STEPS, KEEPOUT_MAX_ROBOTS), in its own document.

    robots x steps <= KEEPOUT_MAX_ROBOT_STEPS joins two fields: JSON Schema cannot state it.
    """
    properties = schemas["Scenario"]["properties"]
    properties["steps"]["maximum"] = settings.max_steps
    properties["robots"]["maxItems"] = settings.max_robots


def _query_parameters_are_never_null(document: dict) -> None:
    """An optional query parameter is absent or a string: FastAPI's ``anyOf [..., null]`` for ``X | None``
    would invite ``?cursor=`` (null sent as empty), which the parameter's own type refuses."""
    for operations in document["paths"].values():
        for operation in operations.values():
            for parameter in operation.get("parameters", []):
                schema = parameter.get("schema", {})
                options = [option for option in schema.get("anyOf", []) if option.get("type") != "null"]
                if len(options) == 1 and len(schema["anyOf"]) == 2:
                    del schema["anyOf"]
                    schema.update(options[0])


def _declare_security(document: dict) -> None:
    """With a key configured, the /v1 operations and /metrics require it; the probes stay open."""
    document["components"]["securitySchemes"] = _SECURITY_SCHEMES
    for path, operations in document["paths"].items():
        if path.startswith("/v1/") or path == "/metrics":
            for operation in operations.values():
                operation["security"] = [{"bearer": []}, {"apiKey": []}]


def _openapi(app: FastAPI) -> dict:
    if app.openapi_schema is None:
        document = get_openapi(title=app.title, version=app.version, summary=app.summary, routes=app.routes)
        _, definitions = models_json_schema([(model, "validation") for model in _EXTRA_SCHEMAS],
                                            ref_template="#/components/schemas/{model}")
        schemas = document.setdefault("components", {}).setdefault("schemas", {})
        for name, schema in definitions.get("$defs", {}).items():
            schemas.setdefault(name, schema)
        # Every operation documents our 422 (a problem listing each field path), so FastAPI's own is unused.
        for name in ("HTTPValidationError", "ValidationError"):
            schemas.pop(name, None)
        _state_configured_limits(schemas, app.state.settings)
        for name in experiments.EXPERIMENT_MODELS:  # `kind` picks the study: it has a default, but must be sent
            schemas[name].setdefault("required", []).append("kind")
        _query_parameters_are_never_null(document)
        if app.state.settings.api_key is not None:
            _declare_security(document)
        app.openapi_schema = document
    return app.openapi_schema
