"""speechmesh-client: Python clients for the speechmesh service (speech in, 3D face animation out).

REST: ``RestClient`` / ``AsyncRestClient``; gRPC: ``GrpcClient`` / ``AsyncGrpcClient`` (imported on first use, so
the REST clients work without the gRPC stubs). Results are ``AnimationResult``; errors ``ApiError`` subclasses.
"""

from __future__ import annotations

from typing import Any

from .audio import AudioFormatError, PcmAudio, chunks, read_wav
from .errors import (
    ApiError,
    AuthenticationError,
    DeadlineExceededError,
    InvalidRequestError,
    ServerBusyError,
    ServerError,
    SpeechmeshClientError,
    TransportError,
    UnavailableError,
)
from .rest import AsyncRestClient, NotesOmittedWarning, RestClient
from .results import AnimationResult, Frame, StreamHeader, StreamStatus, Word

__version__ = "0.1.0"
__all__ = [
    "AnimationResult", "ApiError", "AsyncGrpcClient", "AsyncRestClient", "AudioFormatError", "AuthenticationError",
    "DeadlineExceededError", "Frame", "GrpcClient", "InvalidRequestError", "NotesOmittedWarning", "PcmAudio", "RestClient",
    "ServerBusyError", "ServerError", "SpeechmeshClientError", "StreamHeader", "StreamStatus", "TransportError",
    "UnavailableError", "Word", "chunks", "emotion_event", "read_wav",
]  # fmt: skip
_GRPC = ("GrpcClient", "AsyncGrpcClient", "FrameStream", "AsyncFrameStream", "StreamResult", "emotion_event")


def __getattr__(name: str) -> Any:
    if name in _GRPC:
        from . import grpc_client

        return getattr(grpc_client, name)
    raise AttributeError(f"module 'speechmesh_client' has no attribute {name!r}")
