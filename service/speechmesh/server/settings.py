"""Server settings from flags and ``SPEECHMESH_*`` environment variables (pydantic-settings).

Lists (``SPEECHMESH_API_KEYS``, ``SPEECHMESH_CORS_ORIGINS``) may be JSON or comma-separated. Flags given to
``speechmesh serve`` override the environment.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from ..audio import DEFAULT_MAX_SECONDS
from ..text import MAX_TRANSCRIPT_CHARS


def default_workers() -> int:
    return max(1, os.cpu_count() or 1)


class ServerSettings(BaseSettings):
    """Everything ``speechmesh serve`` can be told; each field is also ``SPEECHMESH_<NAME>``."""

    model_config = SettingsConfigDict(env_prefix="SPEECHMESH_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    grpc_port: int = Field(50051, ge=0, le=65535, description="the gRPC front end's port; 0: no gRPC")
    grpc_max_streams_per_connection: int = Field(
        32, ge=1, description="concurrent gRPC streams one connection may open"
    )
    stream_lookahead_seconds: float = Field(0.3, ge=0, le=5, description="default lookahead of StreamAnimate")
    livelink_forward: str = Field("", description="also send every weights stream's frames, paced, to this Unreal "
                                  "Live Link Face source (HOST:PORT; needs the Python client installed)")  # fmt: skip
    livelink_subject: str = Field("speechmesh", description="the Live Link subject name of forwarded streams")
    a2f_port: int = Field(0, ge=0, le=65535, description="also answer Audio2Face-3D clients on this port (its "
                          "default is 52000); the gRPC port always does. 0: no extra port")  # fmt: skip
    a2f_max_buffer_seconds: float = Field(10.0, gt=0, description="longest AudioWithEmotion buffer (A2F-3D's limit)")
    a2f_max_clip_seconds: float = Field(300.0, gt=0, description="longest Audio2Face-3D stream (A2F-3D's limit)")

    # --- the pipeline ---
    model_dir: Path | None = Field(None, description="model directory; default: the bundled model")
    backend: Literal["model", "procedural"] = Field("model", description="backend of requests that name none")
    engine: Literal["onnx", "torch"] = "onnx"
    onnx_providers: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["CPUExecutionProvider"],
        description="ONNX Runtime execution providers, preferred first; on a GPU with onnxruntime-gpu: "
        "CUDAExecutionProvider,CPUExecutionProvider",
    )
    max_audio_seconds: float = Field(DEFAULT_MAX_SECONDS, gt=0)
    max_upload_bytes: int = Field(32 * 1024 * 1024, gt=0, description="audio file size limit (413 above it)")
    max_text_chars: int = Field(MAX_TRANSCRIPT_CHARS, ge=1, le=MAX_TRANSCRIPT_CHARS,
                                description="longest transcript accepted (400 invalid-text above it)")  # fmt: skip

    # --- slow clients: none may hold a connection or a worker for long ---
    body_timeout_seconds: float = Field(
        15.0, gt=0, description="longest wait for the next chunk of a request body (408 when it does not come)"
    )
    idle_timeout_seconds: float = Field(5.0, gt=0, description="an idle keep-alive connection is closed after this")
    head_timeout_seconds: float = Field(
        10.0, gt=0, description="longest wait for a request's headers (uvicorn alone waits forever: slowloris)"
    )

    # --- the worker pool ---
    workers: int = Field(default_factory=default_workers, ge=1, description="parallel preprocessing workers")
    prepare_mode: Literal["process", "thread"] = Field(
        "process",
        description="processes: pocketsphinx holds the GIL while it aligns, so threads neither scale nor keep "
        "the event loop free; threads start instantly (tests, debugging)",
    )
    prepare_threads: int = Field(
        1,
        ge=1,
        description="torch and BLAS threads per preprocessing worker, and in the server's own process (streaming, "
        "the torch engine); more than cores / workers only spin",
    )
    inference_workers: int = Field(1, ge=1, description="model workers, each with its own ONNX Runtime session")
    threads_per_worker: int = Field(1, ge=1, description="ONNX Runtime intra-op threads per model worker")
    max_batch_size: int = Field(8, ge=1)
    max_batch_wait: float = Field(0.005, ge=0, description="seconds a batch waits for more requests")
    max_batch_padding: float = Field(
        0.2, ge=0, le=1, description="most of a batch's frames that may be padding; 1 with an accelerator"
    )
    queue_length: int = Field(64, ge=1, description="requests held at once; one more gets 503")
    request_timeout: float = Field(60.0, gt=0, description="seconds before a request gets 504")
    warmup: bool = Field(True, description="run one short request through every stage at startup")
    graceful_shutdown_seconds: float = Field(30.0, ge=0)

    # --- access ---
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    api_keys: Annotated[list[SecretStr], NoDecode] = Field(
        default_factory=list, description="bearer keys; when set, every route but /healthz and /readyz needs one"
    )
    api_keys_file: Path | None = Field(
        None, description="a file of bearer keys, one per line (# comments and blank lines ignored), added to api_keys"
    )

    # --- logs ---
    log_format: Literal["text", "json"] = Field(
        "text", description="json: one JSON object per line with request ids (speechmesh serve's default)"
    )
    log_level: str = Field("INFO", description="the root logger's level")

    @field_validator("cors_origins", "api_keys", "onnx_providers", mode="before")
    @classmethod
    def _split_list(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                import json

                return json.loads(text)
            return [part.strip() for part in text.split(",") if part.strip()]
        return value

    def all_api_keys(self) -> list[bytes]:
        """The keys of ``api_keys`` and of ``api_keys_file``, as bytes for a constant-time compare."""
        keys = [k.get_secret_value().strip() for k in self.api_keys]
        if self.api_keys_file is not None:
            keys += read_api_keys_file(self.api_keys_file)
        return [k.encode() for k in dict.fromkeys(keys) if k]

    def uvicorn_options(self) -> dict:
        """Keyword arguments of ``uvicorn.run`` for these settings: idle keep-alive timeout, graceful shutdown, and
        logging left to ``configure_logging`` (no uvicorn log config, no uvicorn access log: the app logs access)."""
        from .uvicorn_protocol import head_timeout_protocol

        return {
            "http": head_timeout_protocol(self.head_timeout_seconds),
            "host": self.host,
            "port": self.port,
            "timeout_keep_alive": max(1, round(self.idle_timeout_seconds)),
            "timeout_graceful_shutdown": int(self.graceful_shutdown_seconds) or None,
            "log_config": None,
            "access_log": False,
            "log_level": self.log_level.lower(),
        }

    def pipeline_settings(self):
        from ..pipeline import PipelineSettings

        return PipelineSettings(
            model_dir=self.model_dir,
            engine=self.engine,
            threads=self.threads_per_worker,
            onnx_providers=tuple(self.onnx_providers),
            max_audio_seconds=self.max_audio_seconds,
            default_backend=self.backend,
        )

    def pool_settings(self):
        from .pool import PoolSettings

        return PoolSettings(
            workers=self.workers,
            prepare_mode=self.prepare_mode,
            inference_workers=self.inference_workers,
            max_batch_size=self.max_batch_size,
            max_batch_wait=self.max_batch_wait,
            max_batch_padding=self.max_batch_padding,
            queue_length=self.queue_length,
            request_timeout=self.request_timeout,
            warmup=self.warmup,
            torch_threads=self.prepare_threads,
        )


def read_api_keys_file(path: Path) -> list[str]:
    """Bearer keys from a file: one per line; blank lines and lines starting with ``#`` are skipped."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(
            f"cannot read the API keys file {str(path)!r} ({exc}); give a UTF-8 file, one key a line."
        ) from None
    keys = [line.strip() for line in text.splitlines()]
    keys = [k for k in keys if k and not k.startswith("#")]
    bad = [i + 1 for i, k in enumerate(keys) if any(ch.isspace() for ch in k)]
    if bad:
        raise ValueError(f"the API keys file {str(path)!r} has keys with spaces inside (key {bad[0]}); one key a line.")
    if not keys:
        raise ValueError(
            f"the API keys file {str(path)!r} holds no keys; write one key a line, or do not give the file."
        )
    return keys
