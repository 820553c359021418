"""The stateless animation service: REST front end (app.py) over a batching worker pool (pool.py).

``create_app(ServerSettings(...))`` builds the FastAPI app; ``speechmesh serve`` runs it with uvicorn. A gRPC
front end submits to the same ``WorkerPool`` (``await pool.submit(request, deadline)``).
"""

from .pool import PoolClosedError, PoolSettings, QueueFullError, RequestTimeoutError, WorkerCrashedError, WorkerPool
from .settings import ServerSettings


def create_app(*args, **kwargs):
    """See app.create_app (imported lazily: FastAPI is only needed to serve HTTP)."""
    from .app import create_app as _create_app

    return _create_app(*args, **kwargs)


__all__ = [
    "PoolClosedError",
    "PoolSettings",
    "QueueFullError",
    "RequestTimeoutError",
    "ServerSettings",
    "WorkerCrashedError",
    "WorkerPool",
    "create_app",
]
