"""The operations area of the REST API: ``/healthz`` and ``/readyz`` (public: balancers and orchestrators),
``/metrics``, ``/problems/{kind}``, and the schema with its interactive docs (``/openapi.json``, ``/docs``)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi import Path as FastAPIPath
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from ..deps import API_KEY, MetricsDep, PoolDep, SettingsDep
from ..problems import KINDS, ModelUnavailableError, NotReadyError
from ..problems import problem_doc as doc

COMMON_RESPONSES = {401: doc("an API key is required"), 422: doc("a field has the wrong type")}
PUBLIC_PATHS = frozenset({"/healthz", "/readyz"})  # never need an API key (load balancers, orchestrators)

router = APIRouter(tags=["operations"])


@router.get("/healthz", summary="Alive")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", summary="Ready: model loaded, pool up",
            responses={503: doc("starting, stopping, or the default backend's model is missing")})  # fmt: skip
async def readyz(pool: PoolDep, settings: SettingsDep) -> JSONResponse:
    if not pool.ready:
        raise NotReadyError("the worker pool is starting or stopping; retry shortly.")
    has_model = pool.pipeline.has_model
    if settings.backend == "model" and not has_model:
        raise ModelUnavailableError("the default backend is 'model' but no model is loaded; give --model-dir, or "
                                    "--backend procedural.")  # fmt: skip
    return JSONResponse({
        "status": "ready",
        "model": pool.pipeline.predictor.card.id if has_model else None,
        "default_backend": settings.backend,
        "backends": ["model", "procedural"] if has_model else ["procedural"],
        "pool": pool.depths(),
        "limits": {"max_audio_seconds": settings.max_audio_seconds, "max_upload_bytes": settings.max_upload_bytes,
                   "max_batch_size": settings.max_batch_size, "queue_length": settings.queue_length,
                   "request_timeout": settings.request_timeout},
    })  # fmt: skip


@router.get("/metrics", summary="Prometheus metrics", response_class=Response, dependencies=API_KEY,
            responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}, 401: COMMON_RESPONSES[401]})  # fmt: skip
async def prometheus(metrics: MetricsDep) -> Response:
    return Response(metrics.render(), media_type=metrics.content_type)


@router.get("/problems/{kind}", summary="What a problem type means", dependencies=API_KEY,
            responses={404: doc("no such problem type"), **COMMON_RESPONSES})  # fmt: skip
async def problem_doc(
    kind: str = FastAPIPath(..., description="a problem's kind", examples=["unknown-style"]),
) -> JSONResponse:
    if kind not in KINDS:
        raise StarletteHTTPException(404, f"no problem type {kind!r}; the types are: {', '.join(KINDS)}.")
    status, title, description = KINDS[kind]
    return JSONResponse({"kind": kind, "status": status, "title": title, "description": description})


# The schema and its docs, as FastAPI serves them, but behind the API key like every route but health.
@router.get("/openapi.json", include_in_schema=False, dependencies=API_KEY)
async def openapi(request: Request) -> JSONResponse:
    return JSONResponse(request.app.openapi())


@router.get("/docs", include_in_schema=False, dependencies=API_KEY)
async def docs(request: Request) -> HTMLResponse:
    return get_swagger_ui_html(openapi_url="/openapi.json", title=f"{request.app.title} - Swagger UI")
