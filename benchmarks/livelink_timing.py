"""When Live Link Face packets leave and arrive, against the frames' own times: the jitter Unreal sees.

    .venv/bin/python benchmarks/livelink_timing.py --write docs/engines.md        # about half a minute

``speechmesh_client.livelink.LiveLinkSender.play`` sends a real clip's frames (the bundled model's weights, 25 fps)
over loopback UDP to a receiver thread in the same process; each packet's arrival time is compared with the time it
was due (the first packet's arrival plus its frame time). Reported: the send lateness (after its due time, as the
sender measures it) and the arrival jitter (arrival − due), p50, p99 and max, in milliseconds. Target: p99 under
10 ms on an idle machine. ``--write`` replaces the section "Live Link timing" of that file and writes
docs/results/livelink_timing.json.
"""

from __future__ import annotations

import argparse
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rest_common import ROOT, machine, results_note, write_section  # noqa: E402

TITLE = "Live Link timing"
RESULTS = "livelink_timing"
CLIP = ROOT.parent / "shared" / "speech" / "cmusphinx_goforward.wav"


def animate(repeats: int) -> tuple[np.ndarray, list[str], float]:
    from speechmesh.audio import decode_audio
    from speechmesh.pipeline import AnimateRequest, Pipeline, PipelineSettings

    animation = Pipeline(PipelineSettings()).run(AnimateRequest(audio=decode_audio(CLIP), text="go forward ten meters"))
    return np.tile(animation.weights, (repeats, 1)), list(animation.weight_names), float(animation.fps)


def percentiles(values_s: list[float]) -> dict[str, float]:
    ms = 1000 * np.asarray(values_s)
    return {"p50_ms": round(float(np.percentile(ms, 50)), 3), "p99_ms": round(float(np.percentile(ms, 99)), 3),
            "max_ms": round(float(ms.max()), 3)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=8, help="the clip's frames this many times over (default 8)")
    p.add_argument("--write", type=Path)
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT / "clients" / "python"))
    from speechmesh_client.livelink import LiveLinkSender

    weights, names, fps = animate(args.repeats)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    arrivals: list[float] = []

    def listen() -> None:
        for _ in range(len(weights)):
            sock.recvfrom(2048)
            arrivals.append(time.perf_counter())

    receiver = threading.Thread(target=listen, daemon=True)
    receiver.start()
    with LiveLinkSender("127.0.0.1", sock.getsockname()[1], fps=fps) as sender:
        start = time.perf_counter() + 0.1
        for i, row in enumerate(weights):
            sender.send_at(start, i / fps, row, names)
        late = list(sender.sent_late_s)
    receiver.join(timeout=10)
    due = start + np.arange(len(arrivals)) / fps
    jitter = (np.asarray(arrivals) - due).tolist()
    result = {
        "frames": len(arrivals), "fps": fps, "seconds": round(len(weights) / fps, 2),
        "send_late": percentiles(late), "arrival_jitter": percentiles(jitter), "target_p99_ms": 10.0,
        "machine": machine(), "command": "benchmarks/livelink_timing.py " + " ".join(argv or sys.argv[1:]),
    }  # fmt: skip
    print(result)
    if args.write:
        rows = [("send lateness (after its due time)", result["send_late"]),
                ("arrival at the receiver (after its due time)", result["arrival_jitter"])]  # fmt: skip
        section = "\n".join([
            f"## {TITLE}", "",
            f"{result['frames']} Live Link Face packets ({result['seconds']} s of the bundled model's frames at "
            f"{fps:g} fps) sent by `speechmesh_client.livelink.LiveLinkSender` over loopback UDP to a receiver in the "
            f"same process, each at its frame's time. Machine: {result['machine']}. Command: `{result['command']}`; "
            f"{results_note(RESULTS)}.", "",
            "| | p50 ms | p99 ms | max ms |", "| --- | --- | --- | --- |",
            *(f"| {label} | {v['p50_ms']} | {v['p99_ms']} | {v['max_ms']} |" for label, v in rows),
            "", f"Target: p99 under {result['target_p99_ms']:g} ms on an idle machine.", "",
        ])  # fmt: skip
        write_section(args.write, TITLE, section, result, RESULTS)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
