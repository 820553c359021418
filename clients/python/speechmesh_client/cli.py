"""``speechmesh-client``: animate a file over REST or gRPC, or stream one to StreamAnimate.

speechmesh-client animate clip.wav --text "go forward ten meters" -o out.glb      # format from the suffix
speechmesh-client animate clip.wav --grpc 127.0.0.1:50051 -o out.npz
speechmesh-client stream clip.wav --grpc 127.0.0.1:50051 --realtime -o frames.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .errors import ApiError, SpeechmeshClientError
from .results import ARRAY_FORMATS, FILE_FORMATS, AnimationResult

SUFFIXES = {"usd": "usdc", **{f: f for f in (*ARRAY_FORMATS, *FILE_FORMATS)}}


def format_of(path: str) -> str:
    if path.lower().endswith(".a2f.json"):
        return "a2f.json"
    suffix = Path(path).suffix.lower().lstrip(".")
    if suffix not in SUFFIXES:
        raise SystemExit(f"speechmesh-client: cannot tell the format from {path!r}; name it with one of "
                         f"{', '.join('.' + s for s in SUFFIXES)} or give --format")  # fmt: skip
    return SUFFIXES[suffix]


def _style(text: str | None) -> Any:
    """A style name, or a JSON mix ``{"calm": 0.5, "lively": 0.5}``."""
    if text and text.lstrip().startswith("{"):
        return json.loads(text)
    return text


def _emotion(text: str | None) -> Any:
    """An emotion name, a JSON mix or list of time codes, or a .json file of either."""
    if text and not text.lstrip().startswith(("{", "[")) and text.lower().endswith(".json") and Path(text).is_file():
        text = Path(text).read_text(encoding="utf-8")
    if text and text.lstrip().startswith(("{", "[")):
        return json.loads(text)
    return text


def summary(result: AnimationResult) -> dict[str, Any]:
    shapes = {
        k: list(getattr(result, k).shape) for k in ("weights", "offsets", "vertices") if getattr(result, k) is not None
    }
    return {"frames": result.frame_count, "fps": result.fps, "duration": result.duration, "model": result.model_id,
            "backend": result.backend, "word_source": result.word_source, "words": len(result.words),
            "notes": result.notes, "arrays": shapes, "request_id": result.request_id,
            "emotion": result.emotion}  # fmt: skip


def cmd_animate(args: argparse.Namespace) -> int:
    fmt = args.format or (format_of(args.out) if args.out else None)
    words = json.loads(Path(args.words).read_text()) if args.words else None
    kw = dict(text=args.text, words=words, style=_style(args.style), format=fmt, content=args.content,
              backend=args.backend, transcribe=args.transcribe, blinks=args.blinks or None, seed=args.seed)  # fmt: skip
    if args.emotion is not None or args.emotion_strength is not None:  # left out, each is the server's default
        kw.update(emotion=_emotion(args.emotion), emotion_strength=args.emotion_strength)
    if args.grpc:
        from .grpc_client import GrpcClient

        with GrpcClient(args.grpc, api_key=args.api_key, timeout=args.timeout) as client:
            result = client.animate(args.file, **kw)
    else:
        from .rest import RestClient

        with RestClient(args.url, api_key=args.api_key, timeout=args.timeout) as client:
            result = client.animate(args.file, **kw)
    if args.out:
        result.save(args.out)
    print(json.dumps({**summary(result), **({"out": args.out} if args.out else {})}))
    return 0


def cmd_stream(args: argparse.Namespace) -> int:
    from .grpc_client import GrpcClient

    started = time.monotonic()
    first = None
    frames = []
    sender = None
    if args.livelink:
        from .livelink import DEFAULT_PORT, LiveLinkSender

        host, _, port = args.livelink.rpartition(":") if ":" in args.livelink else (args.livelink, "", "")
        sender = LiveLinkSender(host.strip("[]"), int(port or DEFAULT_PORT), subject=args.subject)
    with GrpcClient(args.grpc, api_key=args.api_key, timeout=args.timeout) as client:
        stream = client.stream_animate(args.file, realtime=args.realtime, chunk_seconds=args.chunk_ms / 1000.0,
                                       style=_style(args.style), content=args.content, text=args.text,
                                       backend=args.backend, lookahead_seconds=args.lookahead)  # fmt: skip
        for frame in stream:
            first = first if first is not None else frame.received - started
            frames.append(frame)
            if sender is not None and frame.weights is not None and stream.header is not None:
                # frames leave at their own time after the audio's start, a fixed playout delay behind it (the
                # lookahead and a margin for compute), so that they are evenly spaced however they arrive
                delay = args.livelink_delay
                if delay is None:
                    delay = (stream.header.lookahead_seconds if args.realtime else 0.0) + 0.15
                sender.fps = stream.header.fps
                sender.send_at(started + delay, frame.time, frame.weights, stream.header.blendshape_names)
            if args.jsonl:
                values = frame.weights if frame.weights is not None else frame.offsets
                print(json.dumps({"index": frame.index, "time": frame.time,
                                  "values": [] if values is None else values.ravel().round(6).tolist()}))  # fmt: skip
        header, status = stream.header, stream.status
    if args.out:
        doc = {"fps": header.fps if header else None, "names": header.blendshape_names if header else [],
               "frames": [{"index": f.index, "time": f.time,
                           "weights": None if f.weights is None else f.weights.round(6).tolist(),
                           "offsets": None if f.offsets is None else f.offsets.round(6).tolist()} for f in frames]}  # fmt: skip
        Path(args.out).write_text(json.dumps(doc))
    report = {"frames": len(frames), "fps": header.fps if header else None,
              "first_frame_after_s": None if first is None else round(first, 4),
              "server_first_frame_latency_s": status.first_frame_latency if status else None,
              "audio_seconds": status.audio_seconds if status else None,
              "windows": status.windows if status else None, "notes": status.notes if status else []}  # fmt: skip
    if sender is not None:
        late = sorted(sender.sent_late_s)
        report["livelink"] = {"sent": len(late), "subject": sender.subject,
                              "late_ms_p50": round(1000 * late[len(late) // 2], 3) if late else None,
                              "late_ms_p99": round(1000 * late[min(len(late) - 1, int(0.99 * len(late)))], 3)
                              if late else None}  # fmt: skip
        sender.close()
    print(json.dumps(report), file=sys.stderr if args.jsonl else sys.stdout)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="speechmesh-client", description="Client of the speechmesh service.")
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("file", help="the audio file (stream: a WAV file)")
        p.add_argument("--text", help="the transcript")
        p.add_argument("--style", help='a style name or a JSON mix, e.g. \'{"calm": 0.5, "lively": 0.5}\'')
        p.add_argument("--content", choices=["all", "weights", "offsets", "vertices"])
        p.add_argument("--backend", choices=["model", "procedural"])
        p.add_argument("--api-key", help="bearer key (default: $SPEECHMESH_API_KEY)")
        p.add_argument("--timeout", type=float, default=120.0, help="seconds (default 120)")

    p = sub.add_parser("animate", help="animate a whole file (REST by default, --grpc for gRPC)")
    common(p)
    p.add_argument("-o", "--out", help="write the file here; its suffix picks the format (.glb, .usdz, .npz, ...)")
    p.add_argument("--format", help="the output format when it is not the suffix of -o")
    p.add_argument("--words", help="a JSON file of word timestamps [{word, start, end}] instead of --text")
    p.add_argument("--transcribe", action=argparse.BooleanOptionalAction, default=None,
                   help="without text or words: recognise the speech (the REST default)")  # fmt: skip
    p.add_argument("--blinks", action="store_true", help="add seeded natural blinks")
    p.add_argument("--seed", type=int, help="seed of the blinks")
    p.add_argument("--emotion", help='auto (the default), neutral, a name (joy, anger, ...), a JSON mix such as '
                   '\'{"joy": 0.6}\', a JSON list of time codes \'[{"time": 0, "emotion": "joy"}, ...]\', or a .json '
                   "file of either")  # fmt: skip
    p.add_argument("--emotion-strength", type=float, help="0–1: scales every emotion weight (default 1)")
    target = p.add_mutually_exclusive_group()
    target.add_argument("--url", help="REST base URL (default: $SPEECHMESH_URL or http://127.0.0.1:8000)")
    target.add_argument("--grpc", metavar="HOST:PORT", help="use gRPC at this address instead of REST")
    p.set_defaults(func=cmd_animate)

    p = sub.add_parser("stream", help="stream a WAV file to StreamAnimate and print the frames' timing")
    common(p)
    p.add_argument("--grpc", metavar="HOST:PORT", help="gRPC address (default: $SPEECHMESH_GRPC or 127.0.0.1:50051)")
    p.add_argument("--realtime", action="store_true", help="send audio at the pace it is spoken")
    p.add_argument("--chunk-ms", type=float, default=20.0, help="milliseconds of audio per chunk (default 20)")
    p.add_argument("--lookahead", type=float, help="seconds of lookahead (default: the server's)")
    p.add_argument("--jsonl", action="store_true", help="print each frame as a JSON line (the summary to stderr)")
    p.add_argument("-o", "--out", help="write every frame as JSON here")
    p.add_argument(
        "--livelink",
        metavar="HOST[:PORT]",
        help="also send every frame to Unreal's Live Link Face source here (UDP; port 11111 by default)",
    )
    p.add_argument("--subject", default="speechmesh", help="the Live Link subject name (default speechmesh)")
    p.add_argument("--livelink-delay", type=float,
                   help="seconds behind the audio's start that frames leave (default: the lookahead + 0.15 s with "
                        "--realtime, else 0.15 s)")  # fmt: skip
    p.set_defaults(func=cmd_stream)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ApiError as exc:
        where = f"HTTP {exc.status}" if exc.transport == "rest" else exc.code
        print(f"speechmesh-client: error ({where}, {exc.kind or exc.code}): {exc.detail}", file=sys.stderr)
        return 2
    except (SpeechmeshClientError, OSError, ValueError) as exc:
        print(f"speechmesh-client: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
