"""Seed corpora for the fuzz harnesses, written at run time (no committed binaries): tiny audio files in every
accepted container, cut and corrupted variants, word and style JSON, multipart and JSON bodies.

    python fuzz/seeds.py OUT_DIR   # writes OUT_DIR/{audio,words,multipart}/
"""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path

import numpy as np


def audio_seeds() -> dict[str, bytes]:
    """0.15 s tones as WAV (PCM 16, float), FLAC, OGG/Vorbis, Opus, MP3, AIFF, and truncated copies of each."""
    import soundfile as sf

    rate = 16000
    t = np.arange(int(0.15 * rate)) / rate
    tone = (0.3 * np.sin(2 * np.pi * 220 * t)).astype(np.float32)
    stereo = np.stack([tone, -tone], axis=1)
    specs = {"pcm16.wav": ("WAV", "PCM_16", tone), "float.wav": ("WAV", "FLOAT", tone),
             "stereo.flac": ("FLAC", "PCM_16", stereo), "vorbis.ogg": ("OGG", "VORBIS", tone),
             "opus.ogg": ("OGG", "OPUS", tone), "mp3.mp3": ("MP3", "MPEG_LAYER_III", tone),
             "pcm16.aiff": ("AIFF", "PCM_16", tone)}  # fmt: skip
    seeds: dict[str, bytes] = {}
    for name, (fmt, subtype, samples) in specs.items():
        buf = io.BytesIO()
        try:
            sf.write(buf, samples, 48000 if subtype == "OPUS" else rate, format=fmt, subtype=subtype)
        except (sf.LibsndfileError, ValueError, TypeError):  # an old libsndfile without MP3 or Opus
            continue
        data = buf.getvalue()
        seeds[name] = data
        seeds[f"cut-{name}"] = data[: max(12, len(data) // 3)]  # header intact, data cut short
    seeds["header-only.wav"] = seeds["pcm16.wav"][:44]
    return seeds


WORDS = [
    '[{"word": "hello", "start": 0.1, "end": 0.4}]',
    '[{"word": "go", "start": 0.45, "end": 0.7}, {"word": "forward", "start": 0.7, "end": 1.2}]',
    '[{"word": "", "start": 0, "end": 1}]',
    '[{"word": "x", "start": 1e308, "end": 1e309}]',
    '[{"word": "x", "start": 10000000000000000000000000000, "end": 2}]',
    '{"word": "x"}',
    '[[[[[]]]]]',
    '[{"word": "a", "start": true, "end": 0.2}]',
    '[{"word": "x", "start": 1%s, "end": 2}]' % ("0" * 400),  # an int too large for a float
    "[" * 1200,  # nested past the JSON decoder's recursion limit
]
STYLES = ['{"calm": 0.5, "lively": 0.5}', "calm", '{"calm": 1e400}', '{"calm": 100000000000000000000000000000}',
          '{"": 1}', "{not json", '{"calm": [1]}', '{"calm": 1%s}' % ("0" * 400), "{" + '"a":' * 1200]  # fmt: skip


def multipart_seeds(wav: bytes) -> dict[str, bytes]:
    """Inputs of fuzz_multipart: one selector byte (0 multipart, 1 JSON, 2 other) and the body."""
    b = b"--b\r\n"
    part = b'Content-Disposition: form-data; name="%s"\r\n\r\n%s\r\n'
    good = (b + part % (b"text", b"hello there") + b + b'Content-Disposition: form-data; name="audio"; '
            b'filename="a.wav"\r\nContent-Type: audio/wav\r\n\r\n' + wav + b"\r\n--b--\r\n")  # fmt: skip
    return {
        "multipart": b"\x00" + good,
        "multipart-cut": b"\x00" + good[: len(good) // 2],
        "multipart-latin1": b"\x00" + b + part % (b"text", b"caf\xe9") + b"--b--\r\n",
        "multipart-words": b"\x00" + b + part % (b"words", WORDS[1].encode()) + b + part % (b"style", b"calm")
        + b"--b--\r\n",
        "json": b"\x01" + json.dumps({"audio": "UklGRiQAAABXQVZF", "text": "hi", "seed": 3}).encode(),
        "json-bad": b"\x01" + b'{"audio": "!!", "words": [{"word": 1}]}',
        "json-deep": b"\x01" + b"[" * 1200,
        "json-bigint": b"\x01" + b'{"audio": "UklGRiQAAABXQVZF", "seed": 1' + b"0" * 4400 + b"}",
        "other": b"\x02hello",
    }


def write_seeds(out: Path) -> dict[str, int]:
    """Write every corpus under ``out``; returns the number of seeds per corpus."""
    audio = audio_seeds()
    corpora = {
        "audio": audio,
        "words": {f"words-{i}": b"\x00" + w.encode() for i, w in enumerate(WORDS)}
        | {f"style-{i}": b"\x01" + s.encode() for i, s in enumerate(STYLES)},
        "multipart": multipart_seeds(audio["pcm16.wav"]),
    }
    for corpus, seeds in corpora.items():
        (out / corpus).mkdir(parents=True, exist_ok=True)
        for name, data in seeds.items():
            (out / corpus / name).write_bytes(data)
    return {k: len(v) for k, v in corpora.items()}


if __name__ == "__main__":
    print(write_seeds(Path(sys.argv[1] if len(sys.argv) > 1 else "fuzz/corpus")))
