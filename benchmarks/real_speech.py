"""Lip-sync and expression metrics on real speech, for models and the teacher rig, through the service pipeline.

    .venv/bin/python benchmarks/real_speech.py --model default=service/speechmesh/models/default \\
        --model synthetic_only=/path/to/model --corpus 100 --json docs/results/real_speech.json

For every clip of ../shared/speech and the first N clips of ../shared/corpus's held-out speakers (the real
corpus's "val_real" split: speakers of the ground-truth LibriSpeech test-other clips), with its transcript:

- ``procedural``: the teacher rig (the procedural backend);
- ``NAME``: each model given, with the transcript, as served (lips shut over the aligned bilabials:
  teacher/constraints.py);
- ``NAME/raw``: the same network's own output, without that constraint;
- ``NAME/transcribed``: as served, but with no transcript (Whisper tiny.en recognises the words);
- ``NAME/audio-only``: the network with no transcript and recognition off (text branch blanked);

and the four metrics of ``speechmesh.lipsync_metrics`` on the default head: bilabial closure, pause closure,
opening correlation (lip gap vs. RMS loudness over 40 ms) and upper-face activity. The words and phones that the
metrics are measured against come from forced alignment of the transcript.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from speechmesh.audio import decode_audio, loudness_envelope
from speechmesh.corpus.real import is_test_other_ground_truth
from speechmesh.lipsync_metrics import clip_metrics
from speechmesh.pipeline import AnimateRequest, Pipeline, PipelineSettings
from speechmesh.styles import style_vector

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
METRICS = ("bilabial_closure", "pause_closure", "opening_correlation", "upper_face_activity")


def real_clips(corpus_n: int) -> list[tuple[str, Path, str]]:
    out = []
    with open(SHARED / "speech" / "manifest.tsv", newline="") as f:
        out += [(r["file"], SHARED / "speech" / r["file"], r["transcript"]) for r in csv.DictReader(f, delimiter="\t")]
    if corpus_n:
        with open(SHARED / "corpus" / "manifest.tsv", newline="") as f:
            rows = list(csv.DictReader(f, delimiter="\t"))
        held = {r["speaker"] for r in rows if is_test_other_ground_truth(r)}
        out += [(r["file"], SHARED / "corpus" / r["file"], r["transcript"]) for r in rows if r["speaker"] in held][
            :corpus_n
        ]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", action="append", default=[], help="NAME=MODEL_DIR (repeatable)")
    p.add_argument("--corpus", type=int, default=100, help="held-out corpus clips to add to ../shared/speech")
    p.add_argument("--json", type=Path, help="write the full report here")
    p.add_argument(
        "--style",
        action="append",
        default=[],
        help="also run each model, served and raw, in this "
        "style (repeatable, or 'all'; NAME[STYLE] in the report; without: the even mix of the model's styles; "
        "style variants reuse the served request's features, so their real-time factors are the model's alone)",
    )
    p.add_argument("--transcribed", action="store_true", help="also run each model without the transcript, "
                   "recognising the words (slower)")  # fmt: skip
    args = p.parse_args(argv)

    # system -> (pipeline, backend, text: "transcript" | "transcribe" | "none", style)
    systems: dict[str, tuple[Pipeline, str, str, str | None]] = {}
    procedural = Pipeline(PipelineSettings(model_dir=Path("/nonexistent"), engine="torch"))
    systems["procedural"] = (procedural, "procedural", "transcript", None)
    for spec in args.model:
        name, _, path = spec.partition("=")
        served = Pipeline(PipelineSettings(model_dir=Path(path), engine="onnx"))
        raw = Pipeline(PipelineSettings(model_dir=Path(path), engine="onnx", close_bilabials=False))
        systems[name] = (served, "model", "transcript", None)
        systems[f"{name}/raw"] = (raw, "model", "transcript", None)
        if args.transcribed:
            systems[f"{name}/transcribed"] = (served, "model", "transcribe", None)
        systems[f"{name}/audio-only"] = (raw, "model", "none", None)
    template = procedural.template
    # per-style variants reuse the served request's features (alignment and word vectors do not depend on style)
    styled = {}
    for spec in args.model:
        name = spec.partition("=")[0]
        served, raw = systems[name][0], systems[f"{name}/raw"][0]
        wanted = served.styles() if args.style == ["all"] else [s for s in args.style if s in served.styles()]
        for style in wanted:
            styled[f"{name}[{style}]"] = (served, name, style)
            styled[f"{name}[{style}]/raw"] = (raw, name, style)

    per: dict[str, list[dict[str, float]]] = {s: [] for s in [*systems, *styled]}
    seconds = {s: 0.0 for s in [*systems, *styled]}
    audio_total = 0.0
    clips = real_clips(args.corpus)
    for i, (name, path, transcript) in enumerate(clips):
        audio = decode_audio(path)
        fps = None
        reference = None
        for system, (pipe, backend, text, style) in systems.items():
            request = AnimateRequest(audio=audio, text=transcript if text == "transcript" else None, backend=backend,
                                     transcribe=text == "transcribe", style=style)  # fmt: skip
            t0 = time.perf_counter()
            animation = pipe.run(request)
            seconds[system] += time.perf_counter() - t0
            if reference is None:  # the teacher's alignment of the transcript is what metrics measure against
                reference = pipe.prepare(AnimateRequest(audio=audio, text=transcript, backend="procedural")).features
                fps = animation.fps
            assert animation.fps == fps, "systems must share a frame rate to be compared"
            loud = loudness_envelope(audio, fps, window_s=0.04)
            m = clip_metrics(animation.weights, template, reference.words, reference.phones, loud, fps)
            per[system].append({"clip": name, **m})
        prepared_by_model = {}
        for system, (pipe, model_name, style) in styled.items():
            t0 = time.perf_counter()
            if model_name not in prepared_by_model:
                prepared_by_model[model_name] = systems[model_name][0].prepare(
                    AnimateRequest(audio=audio, text=transcript)
                )
            prepared = replace(prepared_by_model[model_name], style=style_vector(pipe.styles(), style))
            animation = pipe.finish(prepared, pipe.infer([prepared])[0])
            seconds[system] += time.perf_counter() - t0
            m = clip_metrics(animation.weights, template, reference.words, reference.phones, loud, fps)
            per[system].append({"clip": name, **m})
        audio_total += audio.duration
        print(f"[{i + 1}/{len(clips)}] {name}", file=sys.stderr)

    summary = {
        system: {
            **{k: round(float(np.nanmean([c[k] for c in rows])), 4) for k in METRICS},
            "real_time_factor": round(seconds[system] / audio_total, 4),
        }
        for system, rows in per.items()
    }
    report = {"clips": len(clips), "audio_seconds": round(audio_total, 1), "summary": summary, "per_clip": per}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps({"clips": len(clips), "summary": summary}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
