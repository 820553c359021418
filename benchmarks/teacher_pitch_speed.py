"""Speed of the teacher's YIN (speechmesh.teacher.pitch.yin) against librosa.yin on the shared speech clips.

Warm: best of ``--repeats`` passes over every clip (16 kHz, the teacher's settings), as milliseconds per second of
audio. Cold: a fresh interpreter's import plus first call on one clip, which for librosa includes compiling its
numba kernels (numba caches some of them on disk, so a second cold run can be faster than the first ever).

    PYTHONPATH=service python benchmarks/teacher_pitch_speed.py [--repeats 5]

Prints one JSON object; nothing is written to docs/.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from shared_data import SPEECH  # noqa: E402

SR = 16000
PARAMS = {"sr": SR, "fmin": 65.0, "fmax": 400.0, "frame_length": 1024, "hop_length": 160}  # the teacher's at 16 kHz
COLD = """
import time, numpy as np, soundfile as sf
t0 = time.perf_counter()
{imp}
x, sr = sf.read({path!r}, dtype="float32")
t1 = time.perf_counter()
f({params})
t2 = time.perf_counter()
print(t1 - t0, t2 - t1)
"""
IMPORTS = {
    "ours": "from speechmesh.teacher.pitch import yin as f",
    "librosa": "import librosa; f = librosa.yin",
}


def clips() -> list[np.ndarray]:
    import soundfile as sf

    out = []
    for path in sorted(SPEECH.glob("*.wav")):
        x, sr = sf.read(path, dtype="float32")
        if sr != SR:
            raise SystemExit(f"{path} is {sr} Hz; this benchmark expects the shared 16 kHz clips")
        out.append(x)
    if not out:
        raise SystemExit(f"no clips in {SPEECH}")
    return out


def warm_ms_per_audio_s(f, xs: list[np.ndarray], repeats: int) -> float:
    f(xs[0], **PARAMS)  # compile / cache before timing
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for x in xs:
            f(x, **PARAMS)
        best = min(best, time.perf_counter() - t0)
    return 1000.0 * best / (sum(len(x) for x in xs) / SR)


def cold(name: str, path: Path) -> dict[str, float]:
    code = COLD.format(
        imp=IMPORTS[name], path=str(path), params="x, " + ", ".join(f"{k}={v!r}" for k, v in PARAMS.items())
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    return {"import_s": float(out[0]), "first_call_s": float(out[1])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    import librosa

    from speechmesh.teacher.pitch import yin

    xs = clips()
    first = sorted(SPEECH.glob("*.wav"))[0]
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {platform.python_version()}",
        "clips": len(xs),
        "audio_s": round(sum(len(x) for x in xs) / SR, 2),
        "warm_ms_per_audio_s": {
            "ours": round(warm_ms_per_audio_s(yin, xs, args.repeats), 3),
            "librosa": round(warm_ms_per_audio_s(librosa.yin, xs, args.repeats), 3),
        },
        "cold": {name: cold(name, first) for name in IMPORTS},
        "librosa_version": librosa.__version__,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
