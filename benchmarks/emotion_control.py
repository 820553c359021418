"""Emotion control on real speech: does each emotion asked for show, can it be told apart, do the lips still work?

For every shared speech clip (../shared/speech, real voices with transcripts) and each backend (the served model,
its lips closed over the bilabials as served, and the teacher rig), the clip is prepared once and animated
neutral and with each of the ten emotions at 1.0. Per emotion:

* **signature rise**: the mean weight of the emotion's signature channels (``teacher/expressions.py``: the upper
  face and lip corners that tell it apart) with it, over the same under ``neutral`` (mean over clips);
* **classifier**: the clip's mean output minus its neutral mean, matched to the nearest expression of the table
  by cosine; the share of clips whose emotion is recovered;
* **lip metrics**: bilabial closure, pause closure and opening correlation (``lipsync_metrics.clip_metrics``) with
  the emotion against neutral: the mean absolute difference over clips (the largest single clip's is in the
  JSON; a clip with a dozen pause frames moves its pause closure by 0.08 for one frame).

Then the cost: a clip of 5–7 s through the whole pipeline, neutral against an emotion given and against auto,
interleaved, median of ``--repeats``.

    PYTHONPATH=service python benchmarks/emotion_control.py [--model DIR] [--write docs/emotion.md]
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))
from rest_common import machine, publish, results_note  # noqa: E402

from shared_data import SPEECH  # noqa: E402

TITLE = "Emotion control on real speech"
LIP_METRICS = ("bilabial_closure", "pause_closure", "opening_correlation")
TARGETS = {"signature_rise": 3.0, "classifier": 0.9, "lip_delta": 0.05, "cost": 0.05}


def clips() -> list[tuple[Path, str]]:
    with open(SPEECH / "manifest.tsv") as f:
        return [(SPEECH / r["file"], r["transcript"]) for r in csv.DictReader(f, delimiter="\t")]


def control(pipe, backend: str) -> dict:
    from speechmesh.audio import loudness_envelope
    from speechmesh.emotion import EMOTIONS
    from speechmesh.lipsync_metrics import clip_metrics
    from speechmesh.pipeline import AnimateRequest
    from speechmesh.teacher.expressions import expression_matrix, signature_channels

    per = {e: {"rise": [], "hit": [], "lips": {m: [] for m in LIP_METRICS}} for e in EMOTIONS}
    for path, text in clips():
        prepared = pipe.prepare(AnimateRequest(path.read_bytes(), text=text, backend=backend, emotion="neutral"))
        fps = pipe.fps
        loud = loudness_envelope(prepared.audio, fps)

        neutral = animate(pipe, prepared, "neutral")
        names = neutral.weight_names
        table = expression_matrix(names)
        unit = table / np.linalg.norm(table, axis=1, keepdims=True)
        base = clip_metrics(neutral.weights, pipe.template, prepared.features.words, prepared.features.phones, loud,
                            fps, names)  # fmt: skip
        for e in EMOTIONS:
            out = animate(pipe, prepared, e)
            sig = signature_channels(e, names)
            per[e]["rise"].append(float(out.weights[:, sig].mean() / max(neutral.weights[:, sig].mean(), 1e-6)))
            diff = out.weights.mean(0) - neutral.weights.mean(0)
            per[e]["hit"].append(EMOTIONS[int(np.argmax(unit @ diff))] == e)
            got = clip_metrics(out.weights, pipe.template, prepared.features.words, prepared.features.phones, loud,
                               fps, names)  # fmt: skip
            for m in LIP_METRICS:
                a, b = got[m], base[m]
                if np.isfinite(a) and np.isfinite(b):
                    per[e]["lips"][m].append(abs(a - b))
    rows = {}
    for e, r in per.items():
        rows[e] = {
            "signature_rise": round(float(np.mean(r["rise"])), 2),
            "min_clip_rise": round(float(np.min(r["rise"])), 2),
            "classifier": round(float(np.mean(r["hit"])), 3),
            **{f"delta_{m}": round(float(np.mean(v)) if v else 0.0, 3) for m, v in r["lips"].items()},
            **{f"max_delta_{m}": round(float(max(v, default=0.0)), 3) for m, v in r["lips"].items()},
        }
    return rows


def animate(pipe, prepared, emotion: str):
    """A prepared clip animated with another emotion (its features, alignment included, reused)."""
    request = replace(prepared.request, emotion=emotion)
    emo = pipe.emotion_of(request, prepared.audio, prepared.features, pipe.fps)
    p = replace(prepared, request=request, emotion=emo)
    return pipe.finish(p, pipe.infer([p])[0])


def cost(pipe, repeats: int) -> dict:
    """Seconds per request through the whole pipeline on the 5–7 s clip, neutral / an emotion given / auto."""
    import soundfile as sf

    from speechmesh.pipeline import AnimateRequest

    path, text = next((p, t) for p, t in clips() if 5.0 <= sf.info(str(p)).duration <= 7.0)
    audio = path.read_bytes()
    kinds = {"neutral": "neutral", "emotion": '{"joy": 0.7, "amazement": 0.3}', "auto": "auto"}
    times: dict[str, list[float]] = {k: [] for k in kinds}
    for e in kinds.values():  # warm every path once
        pipe.run(AnimateRequest(audio, text=text, emotion=e))
    for _ in range(repeats):
        for k, e in kinds.items():
            t0 = time.perf_counter()
            pipe.run(AnimateRequest(audio, text=text, emotion=e))
            times[k].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    return {"clip": path.name, "audio_seconds": round(sf.info(str(path)).duration, 2), "repeats": repeats,
            "median_seconds": {k: round(v, 4) for k, v in med.items()},
            "extra_with_emotion": round(med["emotion"] / med["neutral"] - 1, 4),
            "extra_with_auto": round(med["auto"] / med["neutral"] - 1, 4)}  # fmt: skip


def expression_table() -> dict:
    """The FACS table the numbers came from (docs/emotion.md prints it; its numbers are these)."""
    from speechmesh.teacher.expressions import EXPRESSIONS

    return {e: {"action_units": x.action_units, "channels": dict(x.channels), "signature": list(x.signature)}
            for e, x in EXPRESSIONS.items()}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, help="model directory (default: the bundled model)")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--write", type=Path, help="Markdown file to put the section in (docs/emotion.md)")
    args = ap.parse_args()

    from speechmesh.pipeline import Pipeline, PipelineSettings

    pipe = Pipeline(PipelineSettings(model_dir=args.model))
    card = pipe.predictor.card
    backends = {"model": control(pipe, "model"), "procedural": control(pipe, "procedural")}
    spent = cost(pipe, args.repeats)
    summary = {}
    for b, rows in backends.items():
        summary[b] = {
            "min_signature_rise": min(r["signature_rise"] for r in rows.values()),
            "classifier": round(float(np.mean([r["classifier"] for r in rows.values()])), 3),
            "lip_delta": max(max(r[f"delta_{m}"] for m in LIP_METRICS) for r in rows.values()),
            "max_clip_lip_delta": max(max(r[f"max_delta_{m}"] for m in LIP_METRICS) for r in rows.values()),
        }
    results = {"model": card.id, "model_has_emotion_input": card.config.n_emotions > 0, "clips": len(clips()),
               "machine": machine(), "targets": TARGETS, "summary": summary, "per_emotion": backends,
               "cost": spent, "expressions": expression_table()}  # fmt: skip
    applied = "its own emotion input" if card.config.n_emotions else "the rig's expressions on its output"
    lines = [
        f"## {TITLE}",
        "",
        f"`PYTHONPATH=service python benchmarks/emotion_control.py --write docs/emotion.md` on {machine()}; "
        f"{len(clips())} real clips (`../shared/speech`), model `{card.id}` (emotion through {applied}); "
        f"{results_note('emotion_control')}.",
        "",
        "| backend | lowest signature rise (target ≥ 3×) | classifier (target ≥ 0.9) | largest lip-metric change, "
        "mean over clips (target ≤ 0.05) | largest on one clip |",
        "|---|---|---|---|---|",
        *(
            f"| {b} | {s['min_signature_rise']}× | {s['classifier']} | {s['lip_delta']} | {s['max_clip_lip_delta']} |"
            for b, s in summary.items()
        ),  # fmt: skip
        "",
        "Per emotion, served model:",
        "",
        "| emotion | signature rise | lowest clip | classifier | Δ bilabial closure | Δ pause closure | Δ opening r |",
        "|---|---|---|---|---|---|---|",
        *(
            f"| {e} | {r['signature_rise']}× | {r['min_clip_rise']}× | {r['classifier']} | "
            f"{r['delta_bilabial_closure']} | {r['delta_pause_closure']} | {r['delta_opening_correlation']} |"
            for e, r in backends["model"].items()
        ),  # fmt: skip
        "",
        f"Cost on {spent['clip']} ({spent['audio_seconds']} s, whole pipeline, median of {spent['repeats']}): "
        f"neutral {spent['median_seconds']['neutral']} s, an emotion given {spent['median_seconds']['emotion']} s "
        f"({spent['extra_with_emotion']:+.1%}; target ≤ +5 %), auto {spent['median_seconds']['auto']} s "
        f"({spent['extra_with_auto']:+.1%}).",
        "",
    ]
    publish(args.write, TITLE, "\n".join(lines), results, "emotion_control")


if __name__ == "__main__":
    main()
