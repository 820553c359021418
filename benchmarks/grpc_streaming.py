"""StreamAnimate latency and capacity against a real `speechmesh serve` process (the bundled model by default).

For N concurrent streams (real clips of ../shared/speech, looped, 20 ms PCM16 chunks at real-time pace) it reports:

* first-frame latency: from sending the first audio chunk to receiving the first frame;
* per-frame latency: from the moment a frame could be final (its own audio and the lookahead were sent) to its
  arrival, p50 / p99, i.e. the compute and queueing on top of the lookahead;
* whether the streams kept up: p99 per-frame latency under 250 ms and every status within 1 s of the end;
* the server's CPU (user + system seconds per second, from /proc), on a 2-core machine, and per second of audio
  streamed (CPU milliseconds per stream-second: what a stream costs, less sensitive to other load than latency);
* the model windows each stream ran per second of audio.

    .venv/bin/python benchmarks/grpc_streaming.py --streams 1 4 8 16 24 --write docs/benchmarks.md

``--write`` replaces the section "gRPC streaming (StreamAnimate)" of that file and writes its results to
docs/results/grpc_streaming.json.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import grpc
import numpy as np
import soundfile as sf

ROOT = Path(__file__).resolve().parents[1]
SPEECH = ROOT.parent / "shared" / "speech"
sys.path.insert(0, str(ROOT / "service"))
sys.path.insert(0, str(ROOT / "benchmarks"))
from rest_common import cpu_seconds, free_port, machine, results_note, write_section  # noqa: E402

from speechmesh.server.proto import load  # noqa: E402

pb2, pb2_grpc = load()
CHUNK_S = 0.02
KEEP_UP_P99 = 0.25
TITLE = "gRPC streaming (StreamAnimate)"
RESULTS = "grpc_streaming"


def clip_audio(seconds: float, offset: int) -> np.ndarray:
    with open(SPEECH / "manifest.tsv") as f:
        files = [r["file"] for r in csv.DictReader(f, delimiter="\t")]
    parts, total, k = [], 0, offset
    while total < seconds * 16000:
        x, rate = sf.read(str(SPEECH / files[k % len(files)]), dtype="int16")
        assert rate == 16000
        parts.append(x)
        total += len(x)
        k += 1
    return np.concatenate(parts)[: int(seconds * 16000)]


async def one_stream(stub, audio: np.ndarray, lookahead: float, backend: int) -> dict:
    sent_at: list[float] = []  # time each chunk was sent
    step = int(CHUNK_S * 16000)

    async def gen():
        yield pb2.StreamAnimateRequest(config=pb2.StreamConfig(sample_rate=16000, lookahead_seconds=lookahead,
                                                               backend=backend))  # fmt: skip
        start = time.monotonic()
        for k, i in enumerate(range(0, len(audio), step)):
            await asyncio.sleep(max(0.0, start + k * CHUNK_S - time.monotonic()))
            sent_at.append(time.monotonic())
            yield pb2.StreamAnimateRequest(audio=pb2.AudioChunk(data=audio[i : i + step].tobytes()))
        sent_at.append(time.monotonic())
        yield pb2.StreamAnimateRequest(end=pb2.EndOfStream())

    fps, latencies, first, status, end_sent = 25.0, [], None, None, None
    async for r in stub.StreamAnimate(gen(), timeout=600):
        now = time.monotonic()
        kind = r.WhichOneof("message")
        if kind == "header":
            fps = r.header.fps
        elif kind == "frames":
            if first is None:
                first = now - sent_at[0]
            for f in r.frames.frames:
                need = min((f.index + 1) / fps + lookahead, len(audio) / 16000)  # audio seconds it waits for
                chunk = min(int(np.ceil(need / CHUNK_S)) - 1, len(sent_at) - 1)
                latencies.append(now - sent_at[max(chunk, 0)])
        else:
            status, end_sent = r.status, sent_at[-1]
            tail = now - end_sent
    return {"first": first, "lat": np.array(latencies), "tail": tail, "frames": status.frame_count,
            "windows": status.windows}  # fmt: skip


def thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds per thread of a process, by name (threads of one name summed), from /proc/PID/task."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            text = (task / "stat").read_text()
        except OSError:  # the thread ended meanwhile
            continue
        # the event loop runs on the main thread; Python's own threads (the window batcher) are all "python"
        name = "event loop" if task.name == str(pid) else text[text.index("(") + 1 : text.rfind(")")]
        fields = text[text.rfind(")") + 2 :].split()
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


async def run_level(address: str, n: int, seconds: float, lookahead: float, backend: int) -> list[dict]:
    async with grpc.aio.insecure_channel(address) as channel:
        stub = pb2_grpc.AnimatorStub(channel)
        tasks = []
        for k in range(n):
            tasks.append(asyncio.create_task(one_stream(stub, clip_audio(seconds, k), lookahead, backend)))
            await asyncio.sleep(0.37 / max(1, n))  # staggered starts, as real callers arrive
        return await asyncio.gather(*tasks)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--streams", type=int, nargs="+", default=[1, 4, 8, 16, 24])
    ap.add_argument("--seconds", type=float, default=10.0, help="audio per stream")
    ap.add_argument("--lookahead", type=float, default=0.3)
    ap.add_argument("--backend", choices=["model", "procedural"], default="model")
    ap.add_argument("--model-dir", default=None)
    ap.add_argument("--threads", action="store_true", help="also print the server's CPU per thread name")
    ap.add_argument(
        "--write",
        type=Path,
        help=f"replace the '## {TITLE}' section of this Markdown file and write "
        f"its results to docs/results/{RESULTS}.json",
    )
    args = ap.parse_args()
    port, grpc_port = free_port(), free_port()
    cmd = [sys.executable, "-m", "speechmesh.cli", "serve", "--port", str(port), "--grpc-port", str(grpc_port),
           "--workers", "1", "--prepare-mode", "thread", "--log-format", "text"]  # fmt: skip
    if args.model_dir:
        cmd += ["--model-dir", args.model_dir]
    server = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    address = f"127.0.0.1:{grpc_port}"
    backend = pb2.BACKEND_MODEL if args.backend == "model" else pb2.BACKEND_PROCEDURAL
    try:
        with grpc.insecure_channel(address) as ch:
            grpc.channel_ready_future(ch).result(timeout=180)
        asyncio.run(run_level(address, 1, 2.0, args.lookahead, backend))  # warm: text model, first session runs
        print(f"# {platform.node()} {os.cpu_count()} cores, {platform.processor() or platform.machine()}; "
              f"backend {args.backend}, lookahead {args.lookahead} s, {args.seconds:g} s per stream, {CHUNK_S * 1e3:.0f} ms chunks")  # fmt: skip
        before = machine()
        levels = []
        for n in args.streams:
            c0, t0, th0 = cpu_seconds(server.pid), time.monotonic(), thread_cpu(server.pid)
            results = asyncio.run(run_level(address, n, args.seconds, args.lookahead, backend))
            used = cpu_seconds(server.pid) - c0
            if args.threads:  # where the server's CPU went: the event loop, the window batcher, gRPC's own threads
                th1 = thread_cpu(server.pid)
                spent = sorted(((v - th0.get(k, 0.0), k) for k, v in th1.items()), reverse=True)
                print(f"# {n} streams, CPU ms per stream-second by thread: "
                      + ", ".join(f"{k} {1e3 * v / (n * args.seconds):.1f}" for v, k in spent if v > 0))  # fmt: skip
            cpu = used / (time.monotonic() - t0)
            firsts = np.array([r["first"] for r in results])
            lat = np.concatenate([r["lat"] for r in results])
            # the latency beyond the lookahead: frame latency measures from the moment the frame's audio and
            # lookahead were sent, so it is the compute and queueing alone
            p50, p99 = np.percentile(lat, 50), np.percentile(lat, 99)
            tail = max(r["tail"] for r in results)
            levels.append({"streams": n, "first_frame_p50_ms": round(1e3 * float(np.median(firsts))),
                           "first_frame_max_ms": round(1e3 * float(firsts.max())), "frame_p50_ms": round(1e3 * p50),
                           "frame_p99_ms": round(1e3 * p99), "end_to_status_max_ms": round(1e3 * tail),
                           "server_cores": round(cpu, 2),
                           # CPU per second of audio streamed: less sensitive to other load than latency is
                           "server_cpu_ms_per_stream_s": round(1e3 * used / (n * args.seconds), 1),
                           "windows_per_stream_s": round(sum(r["windows"] for r in results) / (n * args.seconds), 1),
                           "kept_up": bool(p99 < KEEP_UP_P99 and tail < 1.0)})  # fmt: skip
            print(row(levels[-1]), flush=True)
        report = {"backend": args.backend, "model_dir": args.model_dir or "the bundled default model",
                  "lookahead_s": args.lookahead, "audio_s_per_stream": args.seconds, "chunk_ms": round(CHUNK_S * 1e3),
                  "keep_up_p99_ms": round(KEEP_UP_P99 * 1e3), "keep_up_status_ms": 1000, "machine_start": before,
                  "machine_end": machine(), "command": " ".join(["benchmarks/grpc_streaming.py", *sys.argv[1:]]),
                  "levels": levels}  # fmt: skip
        section = render(report)
        print(section)
        if args.write:
            write_section(args.write, TITLE, section, report, RESULTS)
    finally:
        server.terminate()
        server.wait(30)


def row(x: dict) -> str:
    return (f"| {x['streams']} | {x['first_frame_p50_ms']} / {x['first_frame_max_ms']} | {x['frame_p50_ms']} / "
            f"{x['frame_p99_ms']} | {x['end_to_status_max_ms']} | {x['server_cores']:.2f} | "
            f"{x['server_cpu_ms_per_stream_s']:.1f} | {x['windows_per_stream_s']:.1f} | "
            f"{'yes' if x['kept_up'] else 'no'} |")  # fmt: skip


def render(r: dict) -> str:
    """The section, from the report that docs/results/grpc_streaming.json holds."""
    kept = [x for x in r["levels"] if x["kept_up"]]
    lines = [
        f"## {TITLE}",
        "",
        f"Command: `.venv/bin/python {r['command']}` (a real `speechmesh serve` process, {r['model_dir']}, backend "
        f"{r['backend']}, 1 thread preprocessing worker; clients in the benchmark process, real clips looped, "
        f"{r['audio_s_per_stream']:g} s of audio per stream in {r['chunk_ms']} ms PCM16 chunks at real-time pace, "
        f"lookahead {r['lookahead_s']:g} s); {results_note(RESULTS)}. Machine: {r['machine_start']} at the start, "
        f"{r['machine_end']} at the end. Frame latency is measured from the moment a frame could be final (its own "
        'audio and the lookahead were sent), i.e. the compute and queueing on top of the lookahead. "Kept up": p99 '
        f"frame latency < {r['keep_up_p99_ms']} ms and every status within {r['keep_up_status_ms']} ms of EndOfStream.",
        "",
        "| streams | first frame p50 / max (ms) | frame latency p50 / p99 (ms) | end→status max (ms) | "
        "server CPU (cores) | server CPU per stream-second (ms) | windows per stream-second | kept up |",
        "|---|---|---|---|---|---|---|---|",
        *(row(x) for x in r["levels"]),
        "",
        "The first frame needs its own 40 ms of audio and the lookahead before it can be final, so its latency is "
        "that plus the compute. The server's CPU counts the server process alone; the clients ran on the same machine "
        "and took some of its CPU.",
    ]
    if kept:
        most = max(kept, key=lambda x: x["streams"])
        lines.append(f"The most streams that kept up here: {most['streams']}, using {most['server_cores']:.2f} cores.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
