"""The REST front end: FastAPI over the worker pool. ``create_app(settings)`` builds one app with its own pool.

The routes live in one APIRouter per area (``routes/``): animation (``POST /v1/animate``), model (``GET /v1/model``,
``GET /v1/styles``) and operations (``/healthz``, ``/readyz``, ``/metrics``, ``/problems/{kind}``,
``/openapi.json``, ``/docs``). Handlers get the settings, the pool and the metrics through ``Depends``
(``deps.py``), so tests can override them; API keys are a security dependency of every router but health.
Every error is RFC 9457 problem+json (problems.py).
"""

from __future__ import annotations

import asyncio
import logging
import time
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.datastructures import MutableHeaders
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.routing import Match

from ..errors import SpeechmeshError
from ..exporters import CONTENTS, FORMATS, UnknownFormatError, UnsupportedContentError
from .common import bearer_matches
from .common import request_id as new_request_id
from .deps import API_KEY
from .logging import REQUEST_ID as REQUEST_ID_VAR
from .logging import log_access
from .metrics import Metrics
from .pool import PoolClosedError, QueueFullError, WorkerPool
from .problems import (
    PROBLEM_MEDIA_TYPE,
    UnauthorizedError,
    error_headers,
    problem_body,
    problem_response,
    status_of,
)
from .routes import animation, model, operations
from .routes.animation import RESULT_HEADERS
from .settings import ServerSettings

log = logging.getLogger("speechmesh.server")


# --- middleware: request ids, API keys, metrics, last-resort errors ---------------------------------------------


def _routed(scope) -> bool:
    app = scope.get("app")
    routes = getattr(getattr(app, "router", None), "routes", ())
    return any(route.matches(scope)[0] is not Match.NONE for route in routes)


class ServiceMiddleware:
    """Request ids, metrics and access logs, the last-resort 500, and API keys for what no route serves."""

    def __init__(self, app, *, api_keys: list[bytes], metrics: Metrics) -> None:
        self.app = app
        self.api_keys = api_keys
        self.metrics = metrics

    def _authorized(self, scope) -> bool:
        """Routes check the key themselves (the security dependency, so that the schema says which need it); the
        paths no route claims (the web demo, unknown paths) are checked here."""
        if not self.api_keys or _routed(scope):
            return True
        return bearer_matches(dict(scope.get("headers", [])).get(b"authorization", b""), self.api_keys)

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        incoming = dict(scope.get("headers", [])).get(b"x-request-id", b"").decode("latin-1")
        request_id = new_request_id(incoming)
        scope.setdefault("state", {})["request_id"] = request_id
        token = REQUEST_ID_VAR.set(request_id)  # every log line of this request names it
        started = time.perf_counter()
        status = 500
        response_started = False

        async def send_with_id(message) -> None:
            nonlocal status, response_started
            if message["type"] == "http.response.start":
                status, response_started = message["status"], True
                MutableHeaders(scope=message)["X-Request-ID"] = request_id
            await send(message)

        try:
            if not self._authorized(scope):
                exc = UnauthorizedError("this server needs an API key: send `Authorization: Bearer <key>`.")
                response = problem_response(401, exc.kind, exc.detail, headers=error_headers(exc),
                                            instance=scope["path"], request_id=request_id)  # fmt: skip
                await response(scope, receive, send_with_id)
                return
            await self.app(scope, receive, send_with_id)
        except ClientDisconnect:  # the client went away while uploading: nobody to answer
            status = 499
        except Exception:
            log.exception("unhandled error in request %s", request_id)
            if not response_started:
                response = problem_response(500, "internal-error", "an internal error occurred; report the request "
                                            f"id {request_id}.", instance=scope["path"], request_id=request_id)  # fmt: skip
                await response(scope, receive, send_with_id)
        finally:
            route = getattr(scope.get("route"), "path", "other")
            seconds = time.perf_counter() - started
            self.metrics.observe_request(route, scope.get("method", ""), status, seconds)
            log_access(route, scope.get("method", ""), status, seconds, request_id)
            REQUEST_ID_VAR.reset(token)


# --- the app ----------------------------------------------------------------------------------------------------


def create_app(
    settings: ServerSettings | None = None, *, pool: WorkerPool | None = None, grpc: bool = False
) -> FastAPI:
    """An app with its own worker pool (started by the app's lifespan) and its own metrics registry.

    ``grpc``: the lifespan also serves the gRPC front end on ``settings.grpc_port``, over the same pool.
    """
    settings = settings or ServerSettings()
    metrics = Metrics(settings.max_batch_size)
    if pool is None:
        pool = WorkerPool(settings.pipeline_settings(), settings.pool_settings(), observer=metrics)
    else:
        pool.observer = metrics
    metrics.track_depths(pool.depths)

    app = FastAPI(
        title="speechmesh",
        version="0.1.0",
        summary="Speech in, 3D face animation out.",
        description=_DESCRIPTION,
        lifespan=_lifespan(pool, settings, metrics, grpc),
        openapi_url=None,  # served by the operations router, behind the API key
        docs_url=None,
        redoc_url=None,
    )
    keys = settings.all_api_keys()
    app.state.settings, app.state.pool, app.state.metrics, app.state.api_keys = settings, pool, metrics, keys
    for area in (animation, model, operations):
        app.include_router(area.router)
    app.add_middleware(ServiceMiddleware, api_keys=keys, metrics=metrics)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "Content-Type", "X-Request-ID"],
                           expose_headers=RESULT_HEADERS)  # fmt: skip
    _install_error_handlers(app, metrics)
    _mount_web_demo(app)
    if not keys:
        app.openapi = _openapi_without_keys(app)  # type: ignore[method-assign]
    return app


def _openapi_without_keys(app: FastAPI):
    """The schema of a server without API keys says that no route needs one (the routers always declare the
    security dependency; here it lets everyone in, so the schema must not ask for a key)."""
    generate = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = generate()
            schema.get("components", {}).pop("securitySchemes", None)
            for path_item in schema.get("paths", {}).values():
                for operation in path_item.values():
                    operation.pop("security", None)
            app.openapi_schema = schema
        return app.openapi_schema

    return openapi


def _lifespan(pool: WorkerPool, settings: ServerSettings, metrics: Metrics, grpc: bool):
    """Start the pool (and the gRPC front end) with the app; test harnesses may nest a second lifespan on the same
    app: the last one out closes the pool."""
    lifespans = 0

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        nonlocal lifespans
        lifespans += 1
        await asyncio.to_thread(pool.start)
        grpc_server = None
        if grpc:
            from .grpc_server import start_grpc_server

            grpc_server = await start_grpc_server(pool, settings, metrics)
        try:
            yield
        finally:
            lifespans -= 1
            if grpc_server is not None:
                await grpc_server.stop(settings.graceful_shutdown_seconds)
            if lifespans == 0:
                await pool.aclose(settings.graceful_shutdown_seconds)

    return lifespan


WEB_DIR = Path(__file__).parent / "web"  # the built web demo (clients/web, `make web`); not in git


def _mount_web_demo(app: FastAPI) -> None:
    """The web demo at ``/`` when it is built; otherwise ``/`` says how to build it."""
    if (WEB_DIR / "index.html").exists():
        # the router's fallback, not a mount at "/": a mount would answer every path, so OPTIONS /v1/animate got the
        # files' 405 (Allow: GET, HEAD) instead of the route's (Allow: POST)
        app.router.default = StaticFiles(directory=WEB_DIR, html=True)
        return

    @app.get("/", include_in_schema=False, dependencies=API_KEY)  # as the built demo (the middleware checks it)
    async def web_missing() -> HTMLResponse:
        return HTMLResponse("<!doctype html><title>speechmesh</title><p>The web demo is not built: run <code>make "
                            "web</code> (or <code>make run</code>). The API is at <a href=/docs>/docs</a>.</p>")  # fmt: skip


def _install_error_handlers(app: FastAPI, metrics: Metrics) -> None:
    static_valid = {UnknownFormatError: list(FORMATS), UnsupportedContentError: list(CONTENTS)}

    @app.exception_handler(SpeechmeshError)
    async def speechmesh_error(request: Request, exc: SpeechmeshError) -> JSONResponse:
        if isinstance(exc, (QueueFullError, PoolClosedError)):
            metrics.rejected.labels(exc.kind).inc()
        valid = getattr(exc, "valid", None) or next((v for t, v in static_valid.items() if isinstance(exc, t)), None)
        return problem_response(status_of(exc), exc.kind, exc.detail, headers=error_headers(exc),
                                instance=request.url.path, request_id=request.scope["state"].get("request_id"),
                                valid=valid, errors=getattr(exc, "errors", None))  # fmt: skip

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"field": ".".join(str(p) for p in e["loc"]), "message": e["msg"]} for e in exc.errors()]
        detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors)
        return problem_response(422, "invalid-field", f"invalid fields: {detail}.", instance=request.url.path,
                                request_id=request.scope["state"].get("request_id"), errors=errors)  # fmt: skip

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        body = problem_body(exc.status_code, None, str(exc.detail), instance=request.url.path,
                            request_id=request.scope["state"].get("request_id"))  # fmt: skip
        return JSONResponse(body, status_code=exc.status_code, headers=exc.headers, media_type=PROBLEM_MEDIA_TYPE)


_DESCRIPTION = """
Turns speech (audio plus a transcript or word timestamps) into 3D face animation with the joint audio-text
model of Fan et al. 2022, or with the procedural rig (backend `procedural`, no model needed).

`POST /v1/animate` takes multipart/form-data (the audio file in `audio`) or JSON with the audio in base64, and
answers with the file in the requested `format`: `glb` (model/gltf-binary, morph-target animation of the default
head), `usdz`/`usdc`/`usda` (USD), `json` (blendshape weights per frame), `npz`, `npy`, `f32` (arrays).
Metadata comes in headers: `X-Request-ID`, `X-Frame-Count`, `X-FPS`, `X-Shape`, `X-Blendshape-Names`,
`X-Words` (the aligned words), `X-Notes` (for example that a transcript could not be aligned and the clip was
animated from the audio alone), `Server-Timing`; json and npz bodies carry it under `metadata`.

Errors are RFC 9457 `application/problem+json`; `detail` says what to change, `type` is `/problems/<kind>`.
When the server has API keys, every route but `/healthz` and `/readyz` needs `Authorization: Bearer <key>`.

    curl -F audio=@clip.wav -F text="go forward ten meters" -F format=glb http://127.0.0.1:8000/v1/animate -o a.glb
"""
