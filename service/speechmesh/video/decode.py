"""Video files in, frames and audio out, through PyAV (FFmpeg's decoders: any container and codec it knows).

Frames come with their presentation times in seconds, so variable and odd frame rates (29.97, 59.94) keep
their real timing; nothing assumes a constant rate. Every failure is a :class:`VideoError` naming the file.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import VideoError

VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v", ".mpg", ".mpeg")


@dataclass(frozen=True)
class VideoInfo:
    path: Path
    fps: float  # the stream's nominal rate (frames carry their own times)
    width: int
    height: int
    duration: float  # seconds, from the container (0 when it does not say)
    has_audio: bool


def _open(path: Path):
    import av

    try:
        return av.open(str(path))
    except (av.FFmpegError, OSError, UnicodeDecodeError) as exc:
        raise VideoError(f"{path}: not a readable video file ({type(exc).__name__}: {exc}).") from None


def probe(path: str | Path) -> VideoInfo:
    """The video's stream facts; refuses files with no video stream."""
    path = Path(path)
    if not path.is_file():
        raise VideoError(f"{path}: no such file.")
    with _open(path) as container:
        if not container.streams.video:
            raise VideoError(f"{path}: has no video stream; import-video needs talking-face video.")
        stream = container.streams.video[0]
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        duration = float(container.duration / 1_000_000) if container.duration else 0.0
        return VideoInfo(
            path=path,
            fps=float(rate) if rate else 0.0,
            width=int(stream.codec_context.width),
            height=int(stream.codec_context.height),
            duration=duration,
            has_audio=bool(container.streams.audio),
        )


def iter_frames(path: str | Path) -> Iterator[tuple[float, np.ndarray]]:
    """(time in seconds, H × W × 3 uint8 RGB) for every decoded frame, in presentation order."""
    import av

    path = Path(path)
    with _open(path) as container:
        if not container.streams.video:
            raise VideoError(f"{path}: has no video stream.")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        last = -np.inf
        try:
            for frame in container.decode(stream):
                t = float(frame.time) if frame.time is not None else (last + 1.0 / 25 if np.isfinite(last) else 0.0)
                if t <= last:  # a repeated or out-of-order timestamp: keep time strictly increasing
                    continue
                last = t
                yield t, frame.to_ndarray(format="rgb24")
        except av.FFmpegError as exc:
            raise VideoError(f"{path}: the video stream is damaged or truncated ({exc}).") from None


def read_audio(path: str | Path, sample_rate: int = 16000) -> np.ndarray:
    """The first audio stream as mono float32 at ``sample_rate``; a video with no audio is an error."""
    import av

    path = Path(path)
    with _open(path) as container:
        if not container.streams.audio:
            raise VideoError(
                f"{path}: has no audio stream; import-video learns motion from speech, so each video needs its sound."
            )
        resampler = av.AudioResampler(format="flt", layout="mono", rate=sample_rate)
        chunks: list[np.ndarray] = []
        try:
            for frame in container.decode(container.streams.audio[0]):
                for out in resampler.resample(frame):
                    chunks.append(out.to_ndarray().reshape(-1))
            for out in resampler.resample(None):
                chunks.append(out.to_ndarray().reshape(-1))
        except av.FFmpegError as exc:
            raise VideoError(f"{path}: the audio stream is damaged or truncated ({exc}).") from None
    samples = np.concatenate(chunks).astype(np.float32) if chunks else np.zeros(0, np.float32)
    if samples.size < sample_rate // 10:
        raise VideoError(f"{path}: the audio stream holds {samples.size / sample_rate:.2f} s of sound; need ≥ 0.1 s.")
    return samples
