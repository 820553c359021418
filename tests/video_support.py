"""Helpers for the video tests: the shared GRID clips, and videos re-encoded from them with PyAV."""

from __future__ import annotations

from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path

import numpy as np

from shared_data import SHARED

GRID = SHARED / "video" / "grid_s1"


def grid_clip(stem: str) -> Path:
    return GRID / "video" / f"{stem}.mp4"


def read_video(path: Path) -> tuple[list[tuple[float, np.ndarray]], np.ndarray, int]:
    """(time, RGB) frames, mono float32 audio and its rate."""
    import av

    with av.open(str(path)) as c:
        frames = [(float(f.time), f.to_ndarray(format="rgb24")) for f in c.decode(video=0)]
    with av.open(str(path)) as c:
        rate = c.streams.audio[0].rate
        res = av.AudioResampler(format="flt", layout="mono", rate=rate)
        chunks = [o.to_ndarray().reshape(-1) for f in c.decode(audio=0) for o in res.resample(f)]
    return frames, np.concatenate(chunks), rate


def write_video(
    path: Path,
    frames: Iterable[np.ndarray],
    fps: Fraction,
    audio: np.ndarray | None = None,
    rate: int = 16000,
) -> Path:
    """H.264 video at ``fps`` (a Fraction: 30000/1001 for 29.97), with AAC mono audio when given."""
    import av

    frames = list(frames)
    with av.open(str(path), "w") as c:
        vs = c.add_stream("libx264", rate=fps)
        vs.height, vs.width = frames[0].shape[:2]
        vs.pix_fmt = "yuv420p"
        astream = c.add_stream("aac", rate=rate, layout="mono") if audio is not None else None
        for img in frames:
            for pkt in vs.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pkt)
        for pkt in vs.encode():
            c.mux(pkt)
        if astream is not None:
            block = 1024
            for i in range(0, len(audio), block):
                chunk = audio[i : i + block].astype(np.float32)[None]
                frame = av.AudioFrame.from_ndarray(chunk, format="flt", layout="mono")
                frame.rate, frame.pts = rate, i
                for pkt in astream.encode(frame):
                    c.mux(pkt)
            for pkt in astream.encode():
                c.mux(pkt)
    return path


def retimed(frames: list[tuple[float, np.ndarray]], fps: float, duration: float) -> list[np.ndarray]:
    """The frame on screen at each tick of a new frame rate (what a camera at that rate would have caught)."""
    times = np.array([t for t, _ in frames])
    out = []
    for i in range(int(round(duration * fps))):
        k = int(np.searchsorted(times, (i + 0.5) / fps, side="right")) - 1
        out.append(frames[max(k, 0)][1])
    return out
