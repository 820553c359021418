"""Bounded soak of a real `speechmesh serve` on loopback: mixed REST and gRPC Animate calls on the real clips at a
fixed concurrency for a fixed time. Reports every status (the target: zero 5xx), p50/p95/p99 latency per protocol,
and the server's memory (RSS of the server and all its worker processes) sampled over time, with the slope of a
least-squares line after warm-up (flat: no leak).

    python benchmarks/soak.py --minutes 10 --concurrency 32 [--model-dir DIR] [--json out.json]
    python benchmarks/soak.py --minutes 10 --write docs/reliability.md

``--write`` replaces the section "Soak (benchmarks/soak.py)" of that file and writes the full result to
docs/results/soak-MINUTESmin.json.

gRPC calls are mixed in when service/speechmesh/server/grpc_server.py imports; otherwise REST only.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rest_common import clips, free_port, machine, model_dir, process_tree, results_note, start_serve, write_section  # noqa: E402

TITLE = "Soak (benchmarks/soak.py)"


def tree_rss_bytes(pid: int) -> int:
    """RSS of a process and all its descendants (the forkserver and its preprocessing workers), from /proc."""
    total = 0
    for p in process_tree(pid):
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) * 1024
        except OSError:
            pass
    return total


def grpc_available() -> bool:
    try:
        import speechmesh.server.grpc_server  # noqa: F401
    except Exception:  # noqa: BLE001 - any failure to import means: REST only
        return False
    return True


def start_server(port: int, grpc_port: int, model: Path, workers: int, log_path: Path) -> subprocess.Popen:
    env = {**os.environ, "SPEECHMESH_LOG_FORMAT": "json"}
    args = ["--port", str(port), "--grpc-port", str(grpc_port), "--model-dir", str(model), "--workers", str(workers),
            "--prepare-mode", "process"]  # fmt: skip
    return start_serve(args, log_path, env=env)[0]


class Soak:
    def __init__(self, base: str, grpc_target: str | None, seconds: float, concurrency: int, seed: int) -> None:
        self.base, self.grpc_target, self.seconds, self.concurrency = base, grpc_target, seconds, concurrency
        self.rng = random.Random(seed)
        self.clips = [(p.read_bytes(), text, dur) for p, text, dur in clips()]
        self.latency: dict[str, list[float]] = collections.defaultdict(list)
        self.statuses: collections.Counter = collections.Counter()
        self.errors: list[str] = []

    async def rest_call(self, client, audio: bytes, text: str) -> str:
        r = await client.post(f"{self.base}/v1/animate", files={"audio": ("clip.wav", audio, "audio/wav")},
                              data={"text": text, "format": "json", "content": "weights"}, timeout=120)  # fmt: skip
        if r.status_code >= 500 and len(self.errors) < 20:
            self.errors.append(f"REST {r.status_code}: {r.text[:300]}")
        return str(r.status_code)

    async def grpc_call(self, stub, pb2, audio: bytes, text: str) -> str:
        import grpc

        try:
            await stub.Animate(pb2.AnimateRequest(audio=audio, text=text, content=pb2.CONTENT_WEIGHTS), timeout=120)
            return "OK"
        except grpc.aio.AioRpcError as exc:
            if exc.code() != grpc.StatusCode.OK and len(self.errors) < 20:
                self.errors.append(f"gRPC {exc.code().name}: {exc.details()}")
            return exc.code().name

    async def worker(self, end: float, client, stub, pb2) -> None:
        while time.monotonic() < end:
            audio, text, _ = self.rng.choice(self.clips)
            use_grpc = stub is not None and self.rng.random() < 0.5
            t0 = time.perf_counter()
            try:
                status = await (self.grpc_call(stub, pb2, audio, text) if use_grpc
                                else self.rest_call(client, audio, text))  # fmt: skip
            except Exception as exc:  # noqa: BLE001 - a transport failure is a result to count, not a crash
                status = f"transport-{type(exc).__name__}"
                if len(self.errors) < 20:
                    self.errors.append(f"{'gRPC' if use_grpc else 'REST'} {exc!r}")
            proto = "grpc" if use_grpc else "rest"
            self.statuses[(proto, status)] += 1
            if status in ("200", "OK"):
                self.latency[proto].append(time.perf_counter() - t0)

    async def run(self) -> None:
        import httpx2 as httpx

        end = time.monotonic() + self.seconds
        limits = httpx.Limits(max_connections=self.concurrency, max_keepalive_connections=self.concurrency)
        async with httpx.AsyncClient(limits=limits) as client:
            stub = pb2 = channel = None
            if self.grpc_target:
                import grpc

                from speechmesh.server.proto import load

                pb2, pb2_grpc = load()
                channel = grpc.aio.insecure_channel(
                    self.grpc_target, options=[("grpc.max_receive_message_length", 64 << 20)]
                )
                stub = pb2_grpc.AnimatorStub(channel)
            try:
                await asyncio.gather(*(self.worker(end, client, stub, pb2) for _ in range(self.concurrency)))
            finally:
                if channel is not None:
                    await channel.close()


def percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {}
    a = np.asarray(values)
    return {"n": len(values), "p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}  # fmt: skip


def rss_slope(samples: list[tuple[float, int]], warmup_fraction: float = 0.2) -> dict[str, float]:
    """MiB per minute of a least-squares line through the samples after the first ``warmup_fraction`` of the run."""
    t = np.array([s[0] for s in samples])
    rss = np.array([s[1] for s in samples]) / 2**20
    keep = t >= t[0] + warmup_fraction * (t[-1] - t[0])
    slope = float(np.polyfit(t[keep] / 60.0, rss[keep], 1)[0]) if keep.sum() >= 3 else float("nan")
    return {"start_mib": float(rss[0]), "after_warmup_mib": float(rss[keep][0]), "end_mib": float(rss[-1]),
            "max_mib": float(rss.max()), "slope_mib_per_min": slope, "samples": int(len(rss))}  # fmt: skip


async def sample_rss(pid: int, end: float, every: float, out: list[tuple[float, int]]) -> None:
    start = time.monotonic()
    while time.monotonic() < end:
        out.append((time.monotonic() - start, tree_rss_bytes(pid)))
        await asyncio.sleep(every)
    out.append((time.monotonic() - start, tree_rss_bytes(pid)))


async def main_async(args: argparse.Namespace) -> dict:
    model, model_desc = model_dir(args.model_dir)
    started, before = time.strftime("%Y-%m-%d %H:%M"), machine()
    port, grpc_port = free_port(), (free_port() if grpc_available() and not args.rest_only else 0)
    log_path = Path(args.log or "/tmp/speechmesh-soak-server.log")
    proc = start_server(port, grpc_port, model, args.workers, log_path)
    base = f"http://127.0.0.1:{port}"
    try:
        soak = Soak(base, f"127.0.0.1:{grpc_port}" if grpc_port else None, args.minutes * 60, args.concurrency,
                    args.seed)  # fmt: skip
        samples: list[tuple[float, int]] = []
        end = time.monotonic() + args.minutes * 60
        await asyncio.gather(soak.run(), sample_rss(proc.pid, end, args.sample_seconds, samples))
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
    five_xx = sum(n for (proto, status), n in soak.statuses.items()
                  if (proto == "rest" and status.startswith("5")) or status in ("INTERNAL", "UNKNOWN")
                  or status.startswith("transport"))  # fmt: skip
    total = sum(soak.statuses.values())
    by_protocol = {}
    for proto in sorted({p for p, _ in soak.statuses}):
        mine = {status: n for (p, status), n in soak.statuses.items() if p == proto}
        by_protocol[proto] = {
            "requests": sum(mine.values()), "ok": mine.get("200" if proto == "rest" else "OK", 0),
            "server_errors": sum(n for status, n in mine.items() if (proto == "rest" and status.startswith("5"))
                                 or status in ("INTERNAL", "UNKNOWN") or status.startswith("transport")),
        }  # fmt: skip
    return {
        "started": started, "machine_start": before, "machine_end": machine(), "clips": len(soak.clips),
        "by_protocol": by_protocol,
        "minutes": args.minutes, "concurrency": args.concurrency, "workers": args.workers, "model": model_desc,
        "grpc": bool(grpc_port), "cpus": os.cpu_count(), "requests": total,
        "throughput_rps": total / (args.minutes * 60), "server_errors": five_xx,
        "statuses": {f"{p} {s}": n for (p, s), n in sorted(soak.statuses.items())},
        "latency_s": {proto: percentiles(v) for proto, v in soak.latency.items()},
        "rss": rss_slope(samples), "rss_samples": samples, "errors": soak.errors,
    }  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--concurrency", type=int, default=32)
    p.add_argument("--workers", type=int, default=max(1, os.cpu_count() or 1))
    p.add_argument("--model-dir")
    p.add_argument("--rest-only", action="store_true")
    p.add_argument("--sample-seconds", type=float, default=5.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log", help="the server's log file (default /tmp/speechmesh-soak-server.log)")
    p.add_argument("--json", help="write the full result here")
    p.add_argument(
        "--write",
        type=Path,
        help=f"replace the '## {TITLE}' section of this Markdown file "
        "(docs/reliability.md) and write the result to docs/results/soak-MINUTESmin.json",
    )
    args = p.parse_args()
    result = asyncio.run(main_async(args))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    if args.write:
        name = f"soak-{args.minutes:g}min"
        command = " ".join(["python benchmarks/soak.py", *sys.argv[1:]])
        write_section(args.write, TITLE, render(result, name, command), result, name)
    shown = {k: v for k, v in result.items() if k != "rss_samples"}
    print(json.dumps(shown, indent=1))
    sys.exit(1 if result["server_errors"] else 0)


def render(r: dict, name: str, command: str) -> str:
    """The section of docs/reliability.md, from the result that docs/results/NAME.json holds."""
    rss, lat = r["rss"], r["latency_s"]
    grown = rss["slope_mib_per_min"] * r["minutes"] * 0.8  # the line's rise over the run after warm-up
    lines = [
        f"## {TITLE}",
        "",
        f"`python benchmarks/soak.py --minutes {r['minutes']:g} --concurrency {r['concurrency']}` starts `speechmesh "
        "serve` (process workers, REST and gRPC), and that many concurrent clients send the real clips of "
        "../shared/speech with their transcripts, half REST (`format=json, content=weights`), half gRPC Animate "
        "(weights), for the given time. It samples the RSS of the server and all its worker processes every 5 s and "
        "fits a line after the first 20 % (warm-up).",
        "",
        f"Run on {r['started']}, **{r['minutes']:g} minutes**, concurrency {r['concurrency']}, {r['workers']} "
        f"preprocessing processes, {r['model']}, {r['clips']} clips. Machine: {r['machine_start']} at the start, "
        f"{r['machine_end']} at the end. Command: `{command}`; {results_note(name)}.",
        "",
        "| | requests | answered 200 / OK | 5xx / INTERNAL / transport errors | p50 | p95 | p99 | max |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for proto, label in (("rest", "REST"), ("grpc", "gRPC")):
        if proto in r["by_protocol"]:
            b, q = r["by_protocol"][proto], lat.get(proto, {})
            times = " | ".join(f"{q[k]:.2f} s" if k in q else "–" for k in ("p50", "p95", "p99", "max"))
            lines.append(f"| {label} | {b['requests']} | {b['ok']} | {b['server_errors']} | {times} |")
    lines += [
        "",
        f"Throughput {r['throughput_rps']:.1f} requests/s. RSS (server + forkserver + workers): "
        f"{rss['start_mib']:,.0f} MiB at start, {rss['after_warmup_mib']:,.0f} MiB after warm-up, "
        f"{rss['end_mib']:,.0f} MiB at the end, {rss['max_mib']:,.0f} MiB at most, {rss['samples']} samples; slope "
        f"after warm-up **{rss['slope_mib_per_min']:+.1f} MiB/min** ({grown:+.0f} MiB over the "
        f"{r['minutes'] * 0.8:g} minutes after warm-up, {100 * grown / rss['after_warmup_mib']:.1f} %).",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
