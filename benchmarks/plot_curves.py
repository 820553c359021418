"""Plot jawOpen, mouthClose and browInnerUp over time for one real clip, model against teacher, words beneath.

    .venv/bin/python benchmarks/plot_curves.py --model service/speechmesh/models/default \\
        --clip ../shared/speech/librivox_sense_sensibility_0870.wav --out docs/images/curves_model_vs_teacher.png
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from speechmesh.audio import decode_audio  # noqa: E402
from speechmesh.pipeline import AnimateRequest, Pipeline, PipelineSettings  # noqa: E402

SHAPES = ("jawOpen", "mouthClose", "browInnerUp")


def transcript_of(clip: Path) -> str:
    with open(clip.parent / "manifest.tsv", newline="") as f:
        for row in csv.DictReader(f, delimiter="\t"):
            if row["file"] == clip.name:
                return row["transcript"]
    raise SystemExit(f"{clip.name} is not in {clip.parent / 'manifest.tsv'}; pass --text")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--clip", type=Path, required=True)
    p.add_argument("--text")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    text = args.text or transcript_of(args.clip)
    audio = decode_audio(args.clip)
    model = Pipeline(PipelineSettings(model_dir=args.model)).run(AnimateRequest(audio=audio, text=text))
    raw = Pipeline(PipelineSettings(model_dir=args.model, close_bilabials=False)).run(
        AnimateRequest(audio=audio, text=text)
    )
    teacher = Pipeline(PipelineSettings(model_dir=args.model)).run(
        AnimateRequest(audio=audio, text=text, backend="procedural")
    )

    fig, axes = plt.subplots(len(SHAPES) + 1, 1, figsize=(12, 7), sharex=True,
                             gridspec_kw={"height_ratios": [3] * len(SHAPES) + [1]})  # fmt: skip
    for ax, shape in zip(axes, SHAPES, strict=False):
        for anim, label, style in ((teacher, "teacher rig", "--"), (raw, "network alone", ":"),
                                   (model, "model as served (lips shut at aligned P/B/M)", "-")):  # fmt: skip
            ax.plot(anim.times, anim.weights[:, anim.weight_names.index(shape)], style, label=label)
        ax.set_ylabel(shape)
        ax.set_ylim(-0.02, 1.0)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    axes[0].set_title(f"{args.clip.name}: “{text}”", fontsize=9)
    words_ax = axes[-1]
    for i, w in enumerate(model.words):
        words_ax.axvspan(w.start, w.end, color="C2" if i % 2 else "C9", alpha=0.25)
        words_ax.text((w.start + w.end) / 2, 0.5, w.word, ha="center", va="center", fontsize=8, rotation=30)
    words_ax.set_yticks([])
    words_ax.set_xlabel("seconds")
    words_ax.set_xlim(0, audio.duration)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
