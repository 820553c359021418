"""Audio for streams: PCM out of WAV files (stdlib only) and chunk sources paced like a live microphone.

A stream source yields ``bytes`` (audio in the stream's encoding) and, optionally, lists of words as a text-to-speech
engine announces them; ``paced`` delays each chunk until its audio would have been spoken.
"""

from __future__ import annotations

import asyncio
import struct
import time
from collections.abc import AsyncIterable, AsyncIterator, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

PCM16, FLOAT32 = "pcm16", "float32"
BYTES_PER_SAMPLE = {PCM16: 2, FLOAT32: 4}


class AudioFormatError(ValueError):
    """The file is not a WAV this client can stream (send it whole with ``animate`` instead)."""


@dataclass(frozen=True)
class PcmAudio:
    data: bytes  # interleaved samples in ``encoding``
    sample_rate: int
    channels: int
    encoding: str  # pcm16 or float32

    @property
    def seconds(self) -> float:
        return len(self.data) / (BYTES_PER_SAMPLE[self.encoding] * self.channels * self.sample_rate)


def read_wav(path: str | Path) -> PcmAudio:
    """PCM of a RIFF/WAVE file: 16-bit stays PCM16; 8/24/32-bit integer and 32/64-bit float become float32."""
    raw = Path(path).read_bytes()
    if len(raw) < 12 or raw[:4] not in (b"RIFF", b"RIFX") or raw[8:12] != b"WAVE":
        raise AudioFormatError(f"{path} is not a WAV file; convert it (e.g. sox in.flac -b 16 out.wav) to stream it")
    fmt: tuple[int, ...] | None = None
    data: bytes | None = None
    pos = 12
    while pos + 8 <= len(raw):
        cid, size = raw[pos : pos + 4], struct.unpack_from("<I", raw, pos + 4)[0]
        body = raw[pos + 8 : pos + 8 + size]
        if cid == b"fmt ":
            tag, channels, rate, _, _, bits = struct.unpack_from("<HHIIHH", body)
            if tag == 0xFFFE and len(body) >= 26:  # WAVE_FORMAT_EXTENSIBLE: the real tag opens the sub-format GUID
                tag = struct.unpack_from("<H", body, 24)[0]
            fmt = (tag, channels, rate, bits)
        elif cid == b"data":
            data = body
        pos += 8 + size + (size & 1)
    if fmt is None or data is None:
        raise AudioFormatError(f"{path} has no fmt or data chunk")
    tag, channels, rate, bits = fmt
    if tag == 1 and bits == 16:
        return PcmAudio(data[: len(data) // 2 * 2], rate, channels, PCM16)
    if tag == 1 and bits in (8, 24, 32):
        width = bits // 8
        n = len(data) // width
        if bits == 8:
            x = (np.frombuffer(data[:n], np.uint8).astype(np.float32) - 128.0) / 128.0
        elif bits == 24:
            b = np.frombuffer(data[: n * 3], np.uint8).reshape(-1, 3).astype(np.int32)
            v = b[:, 0] | (b[:, 1] << 8) | (b[:, 2] << 16)
            x = (np.where(v >= 1 << 23, v - (1 << 24), v) / float(1 << 23)).astype(np.float32)
        else:
            x = (np.frombuffer(data[: n * 4], "<i4") / float(1 << 31)).astype(np.float32)
        return PcmAudio(x.astype("<f4").tobytes(), rate, channels, FLOAT32)
    if tag == 3 and bits in (32, 64):
        dtype = "<f4" if bits == 32 else "<f8"
        x = np.frombuffer(data[: len(data) // (bits // 8) * (bits // 8)], dtype)
        return PcmAudio(x.astype("<f4").tobytes(), rate, channels, FLOAT32)
    raise AudioFormatError(f"{path}: WAV format tag {tag} with {bits}-bit samples cannot be streamed; use PCM16")


def chunks(audio: PcmAudio, seconds: float = 0.02) -> Iterator[bytes]:
    """The audio cut into pieces of ``seconds`` (whole frames of all channels)."""
    step = max(1, round(seconds * audio.sample_rate)) * BYTES_PER_SAMPLE[audio.encoding] * audio.channels
    for start in range(0, len(audio.data), step):
        yield audio.data[start : start + step]


def chunk_seconds(chunk: bytes, sample_rate: int, channels: int, encoding: str) -> float:
    return len(chunk) / (BYTES_PER_SAMPLE[encoding] * max(1, channels) * sample_rate)


def paced(source: Iterable[Any], sample_rate: int, channels: int, encoding: str, realtime: bool) -> Iterator[Any]:
    """``source`` unchanged; with ``realtime``, each audio chunk waits until the audio before it has played out."""
    start, sent = time.monotonic(), 0.0
    for item in source:
        if realtime and isinstance(item, (bytes, bytearray, memoryview)):
            delay = start + sent - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            sent += chunk_seconds(bytes(item), sample_rate, channels, encoding)
        yield item


async def apaced(source: Iterable[Any] | AsyncIterable[Any], sample_rate: int, channels: int, encoding: str,
                 realtime: bool) -> AsyncIterator[Any]:  # fmt: skip
    """``paced`` for asyncio; takes a plain or an async iterable."""
    start, sent = time.monotonic(), 0.0
    async for item in _aiter(source):
        if realtime and isinstance(item, (bytes, bytearray, memoryview)):
            delay = start + sent - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            sent += chunk_seconds(bytes(item), sample_rate, channels, encoding)
        yield item


async def _aiter(source: Iterable[Any] | AsyncIterable[Any]) -> AsyncIterator[Any]:
    if hasattr(source, "__aiter__"):
        async for item in source:  # type: ignore[union-attr]
            yield item
    else:
        for item in source:  # type: ignore[union-attr]
            yield item
