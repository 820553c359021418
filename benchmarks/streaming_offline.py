"""How far StreamAnimate's frames are from Animate's on the same audio, per model: max and mean absolute difference.

    .venv/bin/python benchmarks/streaming_offline.py --write docs/streaming.md        # a minute or two

For each model (the untrained test model of tests/test_server_support.py, with the paper's dimensions, and the
bundled default model; or ``--model NAME=DIR``, repeatable) a real `speechmesh serve` (one thread preprocessing
worker, no batch wait) animates each clip twice over gRPC: once whole (``Animate``, audio-only: no words and no
recognition, as a stream without words has none) and once streamed in 20 ms PCM16 chunks as fast as they can be
sent, with the server's default lookahead. Reported in weight units (weights are 0..1): the largest and the mean
absolute difference over every frame and blendshape. ``--write`` replaces the section "Streamed against offline:
measured" of that file and writes its results to docs/results/streaming_offline.json.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import soundfile as sf

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rest_common import ROOT, clips, free_port, machine, publish, results_note, start_serve  # noqa: E402

TITLE = "Streamed against offline: measured"
RESULTS = "streaming_offline"
CLIPS = ("cmusphinx_goforward.wav",)
CHUNK_S = 0.02


def stream_requests(pb2, audio: bytes, rate: int):
    yield pb2.StreamAnimateRequest(config=pb2.StreamConfig(sample_rate=rate, encoding=pb2.AUDIO_ENCODING_PCM16))
    step = int(CHUNK_S * rate) * 2
    for i in range(0, len(audio), step):
        yield pb2.StreamAnimateRequest(audio=pb2.AudioChunk(data=audio[i : i + step]))
    yield pb2.StreamAnimateRequest(end=pb2.EndOfStream())


def compare(stub, pb2, path: Path) -> dict:
    request = pb2.AnimateRequest(audio=path.read_bytes(), content=pb2.CONTENT_WEIGHTS, transcribe=False)
    whole = stub.Animate(request, timeout=120)
    offline = np.frombuffer(whole.weights.data, "<f4").reshape(tuple(whole.weights.shape))
    data, rate = sf.read(str(path), dtype="int16")
    frames, lookahead = [], None
    for r in stub.StreamAnimate(stream_requests(pb2, data.tobytes(), rate), timeout=120):
        kind = r.WhichOneof("message")
        if kind == "header":
            lookahead = r.header.lookahead_seconds
        elif kind == "frames":
            frames.extend(f.weights for f in r.frames.frames)
    streamed = np.array(frames, np.float32)
    if streamed.shape != offline.shape:
        raise SystemExit(f"{path.name}: {streamed.shape[0]} streamed frames against {offline.shape[0]} offline")
    diff = np.abs(streamed - offline)
    return {"clip": path.name, "seconds": round(len(data) / rate, 1), "frames": int(offline.shape[0]),
            "lookahead_s": round(lookahead, 3), "max_abs": round(float(diff.max()), 3),
            "mean_abs": round(float(diff.mean()), 4)}  # fmt: skip


def measure(name: str, model: Path, wanted: list[Path]) -> dict:
    import grpc

    from speechmesh.server.proto import load

    pb2, pb2_grpc = load()
    grpc_port = free_port()
    args = ["--port", str(free_port()), "--grpc-port", str(grpc_port), "--model-dir", str(model), "--workers", "1",
            "--prepare-mode", "thread", "--max-batch-wait", "0"]  # fmt: skip
    log = Path(tempfile.gettempdir()) / f"speechmesh-bench-streaming-offline-{model.name}.log"
    proc, _ = start_serve(args, log)
    try:
        with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as channel:
            grpc.channel_ready_future(channel).result(timeout=120)
            stub = pb2_grpc.AnimatorStub(channel)
            return {"model": name, "model_dir": str(model), "clips": [compare(stub, pb2, p) for p in wanted]}
    finally:
        proc.terminate()
        proc.wait(timeout=60)


def render(r: dict) -> str:
    lines = [
        f"## {TITLE}",
        "",
        "Audio-only (no words), streamed in 20 ms PCM16 chunks as fast as they can be sent, with the server's default "
        f"lookahead, against `Animate` on the whole clip; weight units (weights are 0..1). Machine: {r['machine']}. "
        f"Command: `.venv/bin/python benchmarks/streaming_offline.py --write docs/streaming.md`; "
        f"{results_note(RESULTS)}.",
        "",
        "| model | clip | lookahead (s) | max abs | mean abs |",
        "|---|---|---:|---:|---:|",
    ]
    for m in r["models"]:
        for c in m["clips"]:
            lines.append(f"| {m['model']} | {c['clip']} ({c['seconds']:.1f} s) | {c['lookahead_s']:g} | "
                         f"{c['max_abs']:.3f} | {c['mean_abs']:.4f} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", action="append", default=[], help="NAME=MODEL_DIR (repeatable; default: the test "
                    "model and the bundled default model)")  # fmt: skip
    ap.add_argument("--write", type=Path, help=f"replace the '## {TITLE}' section of this Markdown file and write "
                    f"its results to docs/results/{RESULTS}.json")  # fmt: skip
    args = ap.parse_args()
    wanted = [p for p, _, _ in clips() if p.name in CLIPS]
    with tempfile.TemporaryDirectory() as tmp:
        if args.model:
            models = [tuple(spec.split("=", 1)) for spec in args.model]
        else:
            from test_server_support import make_model_dir

            test_model = make_model_dir(Path(tmp) / "test-model")
            models = [("test model (untrained, the paper's dimensions; tests/test_server_support.py)", test_model),
                      ("bundled default model", ROOT / "service" / "speechmesh" / "models" / "default")]  # fmt: skip
        report = {"machine": machine(), "chunk_ms": round(CHUNK_S * 1e3),
                  "models": [measure(name, Path(path), wanted) for name, path in models]}  # fmt: skip
    publish(args.write, TITLE, render(report), report, RESULTS)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
