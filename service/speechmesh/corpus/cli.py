"""The corpus commands, ``synth`` and ``pseudo-label``, for any argparse front end (``add_commands``)."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

DEFAULT_CORPUS = Path("..") / "shared" / "corpus"


def cmd_synth(args: argparse.Namespace) -> int:
    from .synth import synth_corpus

    summary = synth_corpus(
        args.hours, Path(args.out), seed=args.seed, fps=args.fps, progress=not args.quiet, workers=args.workers
    )
    _print(summary, extra={"realtime_factor": round(summary.realtime_factor, 2)})
    return 0


def cmd_pseudo_label(args: argparse.Namespace) -> int:
    from .real import pseudo_label_real

    summary = pseudo_label_real(
        Path(args.corpus), Path(args.out), fps=args.fps, progress=not args.quiet, workers=args.workers
    )
    _print(summary, extra={"realtime_factor": round(summary.realtime_factor, 2)})
    return 0


def _print(summary: object, extra: dict) -> None:
    data = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(summary).items()}
    for key in ("audio_seconds", "produced_seconds", "wall_seconds"):
        data[key] = round(data[key], 1)
    print(json.dumps({**data, **extra}, indent=2))


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``synth`` and ``pseudo-label`` on an argparse sub-command set."""
    p = sub.add_parser("synth", help="make (or resume, or extend) the synthetic teacher-labelled corpus")
    p.add_argument("--hours", type=float, required=True, help="hours of audio the corpus should hold")
    p.add_argument("--out", required=True, help="output folder (manifest layout); rerun with it to resume")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fps", type=float, default=25.0, help="target frame rate")
    p.add_argument("--workers", type=int, help="processes (default: min(2, CPUs))")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("pseudo-label", help="align and teacher-label real speech clips into a manifest dataset")
    p.add_argument("--corpus", default=str(DEFAULT_CORPUS), help="folder with manifest.tsv and the clips")
    p.add_argument("--out", required=True, help="output folder (manifest layout); rerun with it to resume")
    p.add_argument("--fps", type=float, default=25.0, help="target frame rate")
    p.add_argument("--workers", type=int, help="processes (default: min(2, CPUs))")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_pseudo_label)
