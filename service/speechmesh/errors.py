"""Typed errors that front ends map to HTTP statuses and gRPC codes.

Every message says what the caller should change, because it is shown to them as is.
"""

from __future__ import annotations


class SpeechmeshError(Exception):
    """Base of every error a caller can cause or fix."""

    http_status: int = 400
    grpc_code: str = "INVALID_ARGUMENT"
    kind: str = "bad-request"

    def __init__(self, detail: str) -> None:
        super().__init__(detail)
        self.detail = detail


class InvalidAudioError(SpeechmeshError):
    """The bytes are not audio, or the file is corrupt or in an unsupported format."""

    http_status = 415
    kind = "unreadable-audio"


class AudioTooShortError(SpeechmeshError):
    """The audio is empty or shorter than the minimum duration."""

    kind = "audio-too-short"


class AudioTooLongError(SpeechmeshError):
    """The audio is longer than the configured maximum duration."""

    http_status = 413
    grpc_code = "RESOURCE_EXHAUSTED"
    kind = "audio-too-long"


class InvalidWordsError(SpeechmeshError):
    """Caller-supplied word timestamps are malformed or inconsistent with the audio."""

    kind = "invalid-words"


class InvalidTextError(SpeechmeshError):
    """The transcript cannot be used (for example, too long)."""

    kind = "invalid-text"


class UnknownStyleError(SpeechmeshError):
    """The requested speaking style does not exist, or a style mix is not convex."""

    kind = "unknown-style"


class ModelDirError(SpeechmeshError):
    """A model directory is missing files or holds inconsistent ones."""

    http_status = 500
    grpc_code = "FAILED_PRECONDITION"
    kind = "bad-model-directory"


class DatasetError(SpeechmeshError):
    """A dataset folder or manifest is missing files or holds inconsistent ones."""

    kind = "bad-dataset"


class TrainSettingsError(SpeechmeshError):
    """Training settings (flags or a settings file) out of range or at odds with each other."""

    kind = "bad-training-settings"


class TemplateError(SpeechmeshError):
    """A face template or avatar file cannot be read or is inconsistent."""

    kind = "bad-template"


class VideoError(SpeechmeshError):
    """A video file cannot be read, has no audio, or its face cannot be tracked."""

    http_status = 415
    kind = "unreadable-video"


class TrackerModelError(SpeechmeshError):
    """The face tracker's model file is missing, or is not the one it claims to be."""

    http_status = 500
    grpc_code = "FAILED_PRECONDITION"
    kind = "bad-tracker-model"
