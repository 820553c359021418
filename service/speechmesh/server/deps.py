"""What REST handlers get through FastAPI's ``Depends``: the settings, the worker pool, the metrics, the API keys.

Each reads ``request.app.state`` (set by ``create_app``), so a test replaces any of them with
``app.dependency_overrides[get_pool] = lambda: fake_pool``. API keys are a security dependency
(``HTTPBearer``): the schema carries the scheme and /docs has an Authorize button.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .common import bearer_matches
from .metrics import Metrics
from .pool import WorkerPool
from .problems import UnauthorizedError
from .settings import ServerSettings

bearer = HTTPBearer(
    auto_error=False,  # the answer to a missing key is our problem+json 401, not FastAPI's
    scheme_name="apiKey",
    description="When the server has API keys (--api-keys, SPEECHMESH_API_KEYS, a keys file), every route but "
    "/healthz and /readyz needs `Authorization: Bearer <key>`.",
)


def get_settings(request: Request) -> ServerSettings:
    return request.app.state.settings


def get_pool(request: Request) -> WorkerPool:
    return request.app.state.pool


def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


def get_api_keys(request: Request) -> list[bytes]:
    """The server's keys (``ServerSettings.all_api_keys``, read once when the app is made); empty: no keys."""
    return request.app.state.api_keys


SettingsDep = Annotated[ServerSettings, Depends(get_settings)]
PoolDep = Annotated[WorkerPool, Depends(get_pool)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]


def require_api_key(
    request: Request,
    keys: Annotated[list[bytes], Depends(get_api_keys)],
    _credentials: Annotated[HTTPAuthorizationCredentials | None, Security(bearer)] = None,
) -> None:
    """401 unless the request carries one of the keys (constant-time compare); nothing to check without keys."""
    if keys and not bearer_matches(request.headers.get("authorization", ""), keys):
        raise UnauthorizedError("this server needs an API key: send `Authorization: Bearer <key>`.")


API_KEY = [Security(require_api_key)]  # ``dependencies=`` of every route that needs a key
