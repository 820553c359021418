"""The teacher rig's four real-speech metrics and its real-time factor, as JSON.

    .venv/bin/python benchmarks/teacher_metrics.py                     # ../shared/speech, 25 fps, neutral
    .venv/bin/python benchmarks/teacher_metrics.py --corpus 40 --fps 60 --style lively

Clips are aligned with their manifest transcripts (pocketsphinx); ``--corpus N`` adds the first N clips of
../shared/corpus's held-out speakers (``corpus.real``'s "val_real" rule: speakers of LibriSpeech test-other clips
with ground-truth transcripts). The lip gap is measured on the default head (``speechmesh.face.default``). The real-time factor is the
teacher's own time over the audio's duration (alignment excluded; reported separately), after one warm-up call.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

from speechmesh.alignment import align
from speechmesh.audio import decode_audio, loudness_envelope
from speechmesh.corpus.real import is_test_other_ground_truth
from speechmesh.face.template import Template
from speechmesh.lipsync_metrics import clip_metrics
from speechmesh.teacher import teacher_weights

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
METRICS = ("bilabial_closure", "pause_closure", "opening_correlation", "upper_face_activity")


def clips(speech_dir: Path, corpus_dir: Path, corpus_n: int) -> list[tuple[str, Path, str]]:
    """(name, path, transcript) of the speech clips, then of up to ``corpus_n`` held-out corpus clips."""
    out = []
    with open(speech_dir / "manifest.tsv", newline="") as f:
        for row in csv.DictReader(f, delimiter="\t"):
            out.append((row["file"], speech_dir / row["file"], row["transcript"]))
    if corpus_n > 0:
        with open(corpus_dir / "manifest.tsv", newline="") as f:
            rows = list(csv.DictReader(f, delimiter="\t"))
        held = {r["speaker"] for r in rows if is_test_other_ground_truth(r)}  # the real corpus's "val_real" speakers
        rows = [r for r in rows if r["speaker"] in held]
        for row in rows[:corpus_n]:
            out.append((row["file"], corpus_dir / row["file"], row["transcript"]))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--speech", type=Path, default=SHARED / "speech")
    p.add_argument("--corpus-dir", type=Path, default=SHARED / "corpus")
    p.add_argument("--corpus", type=int, default=0, help="also evaluate this many held-out corpus clips")
    p.add_argument("--fps", type=float, default=25.0)
    p.add_argument("--style", default="neutral")
    p.add_argument("--per-clip", action="store_true", help="include every clip's metrics")
    p.add_argument(
        "--template", type=Path, help="a template .npz to measure the lip gap on (default: the default head)"
    )
    args = p.parse_args(argv)

    if args.template is not None:
        template = Template.load(args.template)
    else:
        from speechmesh.face.default import default_template

        template = default_template()
    per_clip, teacher_s, align_s, audio_s, skipped = {}, 0.0, 0.0, 0.0, []
    warmed = False
    for name, path, transcript in clips(args.speech, args.corpus_dir, args.corpus):
        audio = decode_audio(path)
        t0 = time.perf_counter()
        alignment = align(audio, transcript)
        align_s += time.perf_counter() - t0
        if not alignment.ok:
            skipped.append({"clip": name, "reason": alignment.message})
            continue
        if not warmed:  # first call compiles librosa's YIN kernels; a server pays that once
            teacher_weights(audio, alignment.words, alignment.phones, args.fps, args.style)
            warmed = True
        t0 = time.perf_counter()
        weights = teacher_weights(audio, alignment.words, alignment.phones, args.fps, args.style)
        teacher_s += time.perf_counter() - t0
        audio_s += audio.duration
        loud = loudness_envelope(audio, args.fps, window_s=0.04)
        per_clip[name] = clip_metrics(weights, template, alignment.words, alignment.phones, loud, args.fps)

    summary = {k: float(np.nanmean([m[k] for m in per_clip.values()])) if per_clip else float("nan") for k in METRICS}
    report = {
        "fps": args.fps,
        "style": args.style,
        "template": template.name,
        "clips": len(per_clip),
        "audio_seconds": round(audio_s, 2),
        "mean": {k: round(v, 4) for k, v in summary.items()},
        "min": {k: round(float(np.nanmin([m[k] for m in per_clip.values()])), 4) for k in METRICS} if per_clip else {},
        "teacher_real_time_factor": round(teacher_s / max(audio_s, 1e-9), 5),
        "alignment_real_time_factor": round(align_s / max(audio_s, 1e-9), 4),
        "skipped": skipped,
    }
    if args.per_clip:
        report["per_clip"] = {n: {k: round(v, 4) for k, v in m.items()} for n, m in per_clip.items()}
    json.dump(report, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
