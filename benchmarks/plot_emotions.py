"""The default head saying one sentence in each emotion (a row of frames per emotion), and its main channels' curves.

Rendered by the project's own renderer (``face/render.py``) from the served model's output on a real clip; the
frames are taken at the same times in every row, so a column compares the emotions on the same sound.

    PYTHONPATH=service python benchmarks/plot_emotions.py [--model DIR] [--clip WAV] [--out docs/images]
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from shared_data import SPEECH  # noqa: E402

CURVES = ("browInnerUp", "browDownLeft", "eyeWideLeft", "cheekSquintLeft", "mouthSmileLeft", "mouthFrownLeft",
          "noseSneerLeft", "jawOpen")  # fmt: skip
FRAMES = 6
TILE = 150


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, help="model directory (default: the bundled model)")
    ap.add_argument("--clip", type=Path, default=SPEECH / "cmusphinx_goforward.wav")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "images")
    args = ap.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image, ImageDraw

    from speechmesh.emotion import EMOTIONS, NEUTRAL
    from speechmesh.face.render import Camera, render, save_png, vertex_colors
    from speechmesh.pipeline import AnimateRequest, Pipeline, PipelineSettings

    with open(args.clip.parent / "manifest.tsv") as f:
        text = next(r["transcript"] for r in csv.DictReader(f, delimiter="\t") if r["file"] == args.clip.name)
    pipe = Pipeline(PipelineSettings(model_dir=args.model))
    audio = args.clip.read_bytes()
    names = (NEUTRAL, *EMOTIONS)
    runs = {e: pipe.run(AnimateRequest(audio, text=text, emotion=e)) for e in names}
    template = pipe.template
    colours = vertex_colors(template)
    camera = Camera(target=(0.0, -0.01, 0.06), distance=0.55, yaw_deg=12.0, pitch_deg=3.0)
    speaking = [i for w in runs[NEUTRAL].words for i in range(int(w.start * pipe.fps), int(w.end * pipe.fps))]
    picks = np.linspace(speaking[0], speaking[-1], FRAMES).round().astype(int)
    label_w, head_h = 110, 22
    sheet = Image.new("RGB", (label_w + FRAMES * TILE, head_h + len(names) * TILE), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for c, frame in enumerate(picks):
        draw.text((label_w + c * TILE + 6, 5), f"{frame / pipe.fps:.2f} s", fill=(20, 20, 20))
    for r, e in enumerate(names):
        verts = runs[e].vertices
        draw.text((6, head_h + r * TILE + TILE // 2 - 6), e, fill=(20, 20, 20))
        for c, frame in enumerate(picks):
            img = render(verts[frame].astype(np.float64), template.faces, colours, camera, (TILE, TILE), 2)
            sheet.paste(Image.fromarray(img), (label_w + c * TILE, head_h + r * TILE))
    faces = args.out / "emotions_faces.png"
    save_png(np.asarray(sheet), faces)

    fig, axes = plt.subplots(len(CURVES) // 2, 2, figsize=(12, 9), sharex=True)
    t = np.arange(len(runs[NEUTRAL].weights)) / pipe.fps
    cmap = plt.get_cmap("tab20")
    for ax, channel in zip(axes.flat, CURVES, strict=True):
        k = runs[NEUTRAL].weight_names.index(channel)
        for i, e in enumerate(names):
            ax.plot(t, runs[e].weights[:, k], color="black" if e == NEUTRAL else cmap(i), lw=2 if e == NEUTRAL else 1,
                    label=e)  # fmt: skip
        ax.set_title(channel, fontsize=9)
        ax.set_ylim(0, 1)
    axes.flat[0].legend(ncol=4, fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("seconds")
    fig.suptitle(f"{pipe.predictor.card.id}: '{text}' in each emotion", fontsize=10)
    fig.tight_layout()
    curves = args.out / "emotion_curves.png"
    fig.savefig(curves, dpi=90)
    print(faces, curves)


if __name__ == "__main__":
    main()
