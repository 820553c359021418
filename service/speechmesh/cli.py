"""The ``speechmesh`` command line: thin argument parsing over the library, errors printed for people."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from .errors import SpeechmeshError, TrainSettingsError


def cmd_train(args: argparse.Namespace) -> int:
    from .training import TrainSettings, train

    overrides = {"epochs": args.epochs, "seed": args.seed, "batch_size": args.batch_size, "lr": args.lr,
                 "text_model": args.text_model, "fps": args.fps, "patience": args.patience,
                 "model_id": args.model_id, "val_split": args.val_split, "threads": args.threads,
                 "lip_gap_weight": args.lip_gap_weight, "init_from": args.init_from,
                 "phone_features": True if args.phone_features else None,
                 "closure_weight": args.closure_weight, "contact_weight": args.contact_weight,
                 "emotion_share": args.emotion_share,
                 "emotion_only": True if args.emotion_only else None}  # fmt: skip
    try:
        if args.config:
            settings = TrainSettings.from_file(args.config, **overrides)
        else:
            settings = TrainSettings(**{k: v for k, v in overrides.items() if v is not None})
    except ValueError as exc:  # a setting out of range: say which, without a traceback
        raise TrainSettingsError(f"training settings: {exc}") from exc
    if args.modalities or args.fusion:
        settings.model = {**settings.model, **({"modalities": args.modalities} if args.modalities else {}),
                          **({"fusion": args.fusion} if args.fusion else {})}  # fmt: skip
    card = train(args.dataset, args.out, settings, cache_dir=args.cache, resume=not args.restart,
                 log=lambda m: print(m, file=sys.stderr))  # fmt: skip
    print(json.dumps({"model_dir": str(args.out), "best_epoch": card.training.get("best_epoch"),
                      "best_val_loss": card.training.get("best_val_loss")}))  # fmt: skip
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .evaluation import evaluate, write_report

    result = evaluate(args.model, args.dataset, args.split, lips_file=args.lip_vertices,
                      upper_file=args.upper_vertices, engine=args.engine, cache_dir=args.cache)  # fmt: skip
    report = Path(args.report) if args.report else Path(args.model) / f"eval_{args.split}.json"
    write_report(result, report)
    summary = {k: v for k, v in result.items() if k != "per_clip"}
    summary["report"] = str(report)
    print(json.dumps(summary, indent=2))
    return 0


def cmd_export_onnx(args: argparse.Namespace) -> int:
    from .onnx_export import export_onnx
    from .onnx_parity import parity_check

    path = export_onnx(args.model_dir, args.out)
    err = parity_check(args.model_dir, path)
    print(json.dumps({"onnx": str(path), "max_abs_diff_vs_torch": err}))
    return 0 if err <= 1e-4 else 1


def cmd_import_livelink(args: argparse.Namespace) -> int:
    from .datasets.livelink import import_livelink

    manifest = import_livelink(args.csv, args.wav, args.out, subject=args.subject, split=args.split, fps=args.fps)
    print(json.dumps({"manifest": str(manifest)}))
    return 0


def cmd_import_video(args: argparse.Namespace) -> int:
    """Talking-face videos → a manifest of real face motion (see speechmesh.video.importer)."""
    from .video.importer import ImportSettings, import_videos

    settings = ImportSettings(
        out=Path(args.out), subject=args.subject, template=args.template, method=args.method,
        transcripts=Path(args.transcripts) if args.transcripts else None,
        align_dir=Path(args.align_dir) if args.align_dir else None, recognise=args.recognise,
        split_every=args.split_every, tracker_model=Path(args.tracker_model) if args.tracker_model else None,
        fps=args.fps,
    )  # fmt: skip
    summary = import_videos(args.videos, settings, log=lambda m: print(m, file=sys.stderr))
    print(f"imported {summary.clips} clips ({summary.seconds:.1f} s), {summary.frames_tracked} frames tracked, "
          f"{summary.frames_lost} lost, {len(summary.refused)} refused", file=sys.stderr)  # fmt: skip
    print(json.dumps(summary.to_dict(), indent=2))
    return 0 if summary.clips else 2


def cmd_align(args: argparse.Namespace) -> int:
    """Show what the front end makes of a clip: words, phones and notes."""
    from .audio import decode_audio
    from .features import resolve_words
    from .words import phones_to_json, words_to_json

    t0 = time.perf_counter()
    audio = decode_audio(args.audio)
    words, phones, transcript, source, unaligned, notes = resolve_words(
        audio, text=args.text, transcribe_missing=not args.no_transcribe
    )
    print(json.dumps({"duration": audio.duration, "transcript": transcript, "source": source,
                      "words": words_to_json(words), "phones": phones_to_json(phones) if args.phones else len(phones),
                      "unaligned": unaligned, "notes": notes,
                      "seconds": round(time.perf_counter() - t0, 3)}, indent=2))  # fmt: skip
    return 0


def emotion_argument(value: str) -> str:
    """``--emotion`` as the pipeline takes it: a name or JSON text as given, or the text of a ``.json`` file (a
    time-coded list is easier to keep in a file than to quote on a command line)."""
    path = Path(value)
    if value.strip()[:1] not in ("{", "[") and path.suffix.lower() == ".json" and path.is_file():
        return path.read_text(encoding="utf-8")
    return value


def cmd_animate(args: argparse.Namespace) -> int:
    """One file in, one file out, through the same pipeline as the service; stage timings on stderr."""
    from .exporters import encode, format_from_extension
    from .pipeline import AnimateRequest, Pipeline, PipelineSettings

    started = time.perf_counter()
    fmt = args.format or format_from_extension(args.out)
    words = Path(args.words).read_text() if args.words else None
    settings = PipelineSettings(model_dir=Path(args.model) if args.model else None, engine=args.engine)
    pipeline = Pipeline(settings)
    request = AnimateRequest(audio=Path(args.audio).read_bytes(), text=args.text, words=words, style=args.style,
                             backend=args.backend, transcribe=not args.no_transcribe, blinks=args.blinks,
                             seed=args.seed, emotion=emotion_argument(args.emotion),
                             emotion_strength=args.emotion_strength)  # fmt: skip
    animation = pipeline.run(request)
    t0 = time.perf_counter()
    avatar = Path(args.avatar).read_bytes() if args.avatar else None
    encoded = encode(animation, fmt, args.content, avatar_glb=avatar)
    encode_s = time.perf_counter() - t0
    Path(args.out).write_bytes(encoded.data)
    timings = {**animation.metadata["timings"], "encode": encode_s, "total": time.perf_counter() - started}
    print(" ".join(f"{k}={v:.3f}s" if k != "batch_size" else f"{k}={v}" for k, v in timings.items()),
          file=sys.stderr)  # fmt: skip
    for note in animation.metadata["notes"]:
        print(f"note: {note}", file=sys.stderr)
    print(json.dumps({"out": args.out, "format": fmt, "frames": animation.n_frames, "fps": animation.fps,
                      "bytes": len(encoded.data), "transcript": animation.metadata["transcript"],
                      "emotion": animation.metadata.get("emotion"),
                      **{k: v for k, v in encoded.metadata.items() if k in ("unmatched", "missing")}}))  # fmt: skip
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """Animate a real clip with the bundled model into a glb, to see the whole pipeline work."""
    clip = Path(__file__).resolve().parents[3].parent / "shared" / "speech" / "cmusphinx_goforward.wav"
    if not clip.is_file():
        print("demo clip not found; run `speechmesh animate AUDIO --text ... -o out.glb` on a file of yours",
              file=sys.stderr)  # fmt: skip
        return 1
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ns = build_parser().parse_args(["animate", str(clip), "--text", "go forward ten meters", "-o", str(out)])
    return cmd_animate(ns)


def cmd_serve(args: argparse.Namespace) -> int:
    """The REST service under uvicorn; flags override SPEECHMESH_* environment variables."""
    import os

    from .server.pool import start_forkserver
    from .server.settings import ServerSettings

    flags = {k: v for k, v in vars(args).items() if k not in ("func", "command") and v is not None}
    os.environ.setdefault("SPEECHMESH_LOG_FORMAT", "json")  # a service logs JSON lines; SPEECHMESH_LOG_FORMAT=text
    settings = ServerSettings(**flags)
    if settings.prepare_mode == "process":  # its preload takes seconds: let it run while the web stack imports
        start_forkserver(settings.pool_settings().torch_threads)

    import uvicorn

    from .server.app import create_app
    from .server.logging import configure_logging

    configure_logging(settings.log_format, settings.log_level)
    print(f"speechmesh: serving http://{settings.host}:{settings.port} and gRPC on port {settings.grpc_port}",
          file=sys.stderr)  # fmt: skip
    uvicorn.run(create_app(settings, grpc=settings.grpc_port > 0), **settings.uvicorn_options())
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="speechmesh", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train the joint audio-text model on a dataset")
    p.add_argument(
        "--dataset",
        required=True,
        action="append",
        help="KIND:DIR, e.g. faceformer:/data/BIWI or manifest:corpus/ (repeat to train on several)",
    )
    p.add_argument("--val-split", help="validation split(s), comma-separated (default: val)")
    p.add_argument("--threads", type=int, help="torch threads")
    p.add_argument(
        "--lip-gap-weight",
        type=float,
        help="weight of an auxiliary lip-opening loss (weights datasets on the default head; 0: plain MSE)",
    )
    p.add_argument(
        "--phone-features",
        action="store_true",
        help="give the text branch each frame's phones too (identity and timing), not only word vectors",
    )
    p.add_argument("--init-from", help="warm start from this model directory's weights")
    p.add_argument(
        "--closure-weight",
        type=float,
        help="extra weight of the lip-gap loss on P/B/M frames (a frame counts 1 + W times; default 0)",
    )
    p.add_argument(
        "--contact-weight",
        type=float,
        help="weight of an L1 pull to shut lips at P/B/M frames where the target's are shut (default 0)",
    )
    p.add_argument(
        "--emotion-share",
        type=float,
        help="share of clips trained with a sampled emotion input and its expression on the target (0: no input)",
    )
    p.add_argument(
        "--emotion-only",
        action="store_true",
        help="train only the emotion input's weights of an --init-from model (its answers without emotion kept)",
    )
    p.add_argument("--out", required=True, help="model directory to write (resumes when it holds a checkpoint)")
    p.add_argument("--epochs", type=int)
    p.add_argument("--config", help="JSON training settings (fields of TrainSettings; 'model' for architecture)")
    p.add_argument("--seed", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--fps", type=float)
    p.add_argument("--text-model", help="'minilm' (bundled) or a local Hugging Face folder, e.g. GPT-2")
    p.add_argument("--modalities", choices=["audio+text", "audio", "text"], help="ablation: input modalities")
    p.add_argument("--fusion", choices=["tensor", "concat"], help="ablation: fusion of the two branches")
    p.add_argument("--patience", type=int, help="stop after N epochs without a better validation loss")
    p.add_argument("--model-id")
    p.add_argument("--cache", help="feature cache folder (default: OUT/cache)")
    p.add_argument("--restart", action="store_true", help="ignore an existing checkpoint")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="LVE, FDD, vertex and weight errors on a dataset split")
    p.add_argument("--model", required=True)
    p.add_argument("--dataset", required=True, action="append", help="KIND:DIR (repeat to join several)")
    p.add_argument("--split", default="test_a")
    p.add_argument("--lip-vertices", help="file of lip vertex indices (BIWI/VOCASET)")
    p.add_argument("--upper-vertices", help="file of upper-face vertex indices (BIWI/VOCASET)")
    p.add_argument("--engine", choices=["torch", "onnx"], default="torch")
    p.add_argument("--report", help="where to write the JSON report (default MODEL/eval_SPLIT.json)")
    p.add_argument("--cache")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("export-onnx", help="export a model directory to ONNX and check parity with torch")
    p.add_argument("model_dir")
    p.add_argument("--out")
    p.set_defaults(func=cmd_export_onnx)

    p = sub.add_parser("import-livelink", help="turn a Live Link Face CSV + WAV into a training manifest")
    p.add_argument("--csv", required=True)
    p.add_argument("--wav", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--subject", required=True)
    p.add_argument("--split", default="train")
    p.add_argument("--fps", type=float)
    p.set_defaults(func=cmd_import_livelink)

    p = sub.add_parser("import-video", help="turn talking-face videos into a training manifest of real face motion")
    p.add_argument("videos", nargs="+", help="video files or folders of them")
    p.add_argument("--out", required=True, help="dataset folder to write (resumes an interrupted import)")
    p.add_argument("--subject", required=True, help="the speaker's name: the style the model learns")
    words = p.add_mutually_exclusive_group()
    words.add_argument("--transcripts", help="file of 'CLIP_NAME transcript' lines, or a JSON {name: transcript}")
    words.add_argument("--align-dir", help="folder of GRID-style CLIP_NAME.align word alignments")
    words.add_argument("--recognise", action="store_true", help="recognise the speech (Whisper tiny.en)")
    p.add_argument("--template", default="default", help="'default' (speechmesh's head) or an ARKit-named .glb")
    p.add_argument("--method", choices=["landmarks", "blendshape"], default="landmarks",
                   help="targets from a landmark solve (default) or from MediaPipe's calibrated scores")  # fmt: skip
    p.add_argument("--split-every", type=int, default=10, help="every Nth clip is held out as 'test' (default 10)")
    p.add_argument("--tracker-model", help="your own MediaPipe face_landmarker.task (default: the bundled one)")
    p.add_argument("--fps", type=float, default=25.0, help="frame rate of the targets (the model's)")
    p.set_defaults(func=cmd_import_video)

    p = sub.add_parser("align", help="print the timed words and phones the front end finds in a clip")
    p.add_argument("audio")
    p.add_argument("--text")
    p.add_argument("--no-transcribe", action="store_true")
    p.add_argument("--phones", action="store_true", help="list every phone")
    p.set_defaults(func=cmd_align)

    from .exporters.base import CONTENTS, FORMATS  # light: no model or audio stack

    p = sub.add_parser("animate", help="animate one audio file into one output file")
    p.add_argument("audio")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--text", help="the transcript (aligned to the audio)")
    group.add_argument("--words", help="JSON file of [{word, start, end}] in seconds")
    p.add_argument("--style", help="a style name, or JSON weights of a mix")
    p.add_argument("--backend", choices=["model", "procedural"], default="model")
    p.add_argument("--content", choices=CONTENTS, default="all")
    p.add_argument("--format", help=f"{' '.join(FORMATS)} (default: from the extension of -o)")
    p.add_argument("--avatar", help="an ARKit-named .glb to animate instead of the default head")
    p.add_argument("--model", help="model directory (default: the bundled model)")
    p.add_argument("--engine", choices=["onnx", "torch"], default="onnx")
    p.add_argument("--blinks", action="store_true", help="add seeded natural blinks")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-transcribe", action="store_true", help="without --text: audio-only, no recognition")
    p.add_argument("--emotion", default="auto",
                   help="auto (from the voice and words), neutral, a name (joy, anger, ...), a JSON mix such as "
                   '\'{"joy": 0.6}\', a JSON list of time codes \'[{"time": 0, "emotion": "joy"}, ...]\', or a .json '
                   "file of either")  # fmt: skip
    p.add_argument("--emotion-strength", type=float, default=1.0, help="0–1: scales every emotion weight")
    p.add_argument("-o", "--out", required=True)
    p.set_defaults(func=cmd_animate)

    from .corpus.cli import add_commands as add_corpus_commands

    add_corpus_commands(sub)  # synth, pseudo-label

    p = sub.add_parser("serve", help="run the REST service (uvicorn); flags override SPEECHMESH_* variables")
    p.add_argument("--host", help="default 127.0.0.1")
    p.add_argument("--port", type=int, help="default 8000")
    p.add_argument("--grpc-port", type=int, help="default 50051; 0 turns gRPC off")
    p.add_argument(
        "--livelink-forward",
        metavar="HOST:PORT",
        help="also send every stream's frames to this Unreal Live Link Face source",
    )
    p.add_argument("--livelink-subject", help="the Live Link subject of forwarded streams (default speechmesh)")
    p.add_argument("--a2f-port", type=int, help="also answer Audio2Face-3D clients here (theirs is 52000)")
    p.add_argument("--model-dir", help="model directory (default: the bundled model)")
    p.add_argument("--backend", choices=["model", "procedural"], help="backend of requests that name none")
    p.add_argument("--engine", choices=["onnx", "torch"])
    p.add_argument("--workers", type=int, help="preprocessing workers (default: the number of cores)")
    p.add_argument("--prepare-mode", choices=["process", "thread"], help="preprocessing workers' kind")
    p.add_argument("--prepare-threads", type=int, help="torch and BLAS threads per preprocessing worker (default 1)")
    p.add_argument("--inference-workers", type=int, help="model workers, each with its own ONNX Runtime session")
    p.add_argument("--threads-per-worker", type=int, help="ONNX Runtime threads per model worker")
    p.add_argument("--max-batch-size", type=int)
    p.add_argument("--max-batch-wait", type=float, help="seconds a batch waits for more requests")
    p.add_argument("--max-batch-padding", type=float, help="most of a batch's frames that may be padding (0-1)")
    p.add_argument("--queue-length", type=int, help="requests held at once; one more gets 503")
    p.add_argument("--request-timeout", type=float, help="seconds before a request gets 504")
    p.add_argument("--max-audio-seconds", type=float)
    p.add_argument("--max-upload-bytes", type=int)
    p.add_argument("--cors-origins", help="comma-separated origins allowed to call from a browser")
    p.add_argument("--api-keys", help="comma-separated bearer keys (better: SPEECHMESH_API_KEYS)")
    p.add_argument("--api-keys-file", help="file of bearer keys, one per line (# comments allowed)")
    p.add_argument("--log-format", choices=["json", "text"], help="default json (SPEECHMESH_LOG_FORMAT)")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("demo", help="animate a real clip with the bundled model into a glb")
    p.add_argument("-o", "--out", default=".cache/demo/goforward.glb")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except SpeechmeshError as exc:
        print(f"speechmesh: error: {exc.detail}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
