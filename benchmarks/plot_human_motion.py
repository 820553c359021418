"""A held-out GRID clip: the video with its tracked lips, the default head posed by the imported targets and
by the model, and every system's lip opening against the speaker's over time.

    .venv/bin/python benchmarks/plot_human_motion.py --dataset DATA/grid_s1 --clip s1_bbaf2n --style s1 \\
        --model new=service/speechmesh/models/default --model old=DATA/models/v1 --out docs/images/human_motion.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from speechmesh.audio import decode_audio  # noqa: E402
from speechmesh.datasets import load_dataset  # noqa: E402
from speechmesh.face.default import default_template  # noqa: E402
from speechmesh.face.render import Camera, render_template  # noqa: E402
from speechmesh.lipsync_metrics import lip_gap  # noqa: E402
from speechmesh.pipeline import AnimateRequest, Pipeline, PipelineSettings  # noqa: E402
from speechmesh.video.decode import iter_frames  # noqa: E402
from speechmesh.video.targets import LIP_INNER_LOWER, LIP_INNER_UPPER, LIP_OUTER_LOWER, LIP_OUTER_UPPER  # noqa: E402
from speechmesh.video.tracker import Track  # noqa: E402

LIPS = LIP_OUTER_UPPER + LIP_OUTER_LOWER + LIP_INNER_UPPER + LIP_INNER_LOWER


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", type=Path, required=True)
    p.add_argument("--clip", required=True, help="an example id of the dataset's test split")
    p.add_argument("--model", action="append", default=[], help="NAME=MODEL_DIR (the first is rendered)")
    p.add_argument("--style", help="the real-face style")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)

    dataset = load_dataset(f"manifest:{args.dataset}")
    ex = dataset.example(args.clip)
    template = default_template()
    audio = decode_audio(ex.audio_path)
    human = np.load(args.dataset / "opening" / f"{ex.id}.npy")
    target = np.load(ex.target_path)
    track = Track.load(args.dataset / "tracks" / f"{ex.id}.npz")
    fps = ex.target_fps
    curves = {"imported targets": lip_gap(np.nan_to_num(target), template)}
    rendered = None
    for spec in args.model:
        name, _, path = spec.partition("=")
        pipe = Pipeline(PipelineSettings(model_dir=Path(path)))
        style = args.style if args.style in pipe.styles() else None
        weights = pipe.run(AnimateRequest(audio=audio, words=ex.words, style=style)).weights
        curves[f"{name}{f' ({style})' if style else ''}"] = lip_gap(weights, template)
        rendered = weights if rendered is None else rendered
    teacher = Pipeline(PipelineSettings(model_dir=Path("/nonexistent")))
    curves["teacher rig"] = lip_gap(teacher.run(AnimateRequest(audio=audio, words=ex.words, backend="procedural")).weights,
                                    template)  # fmt: skip

    t = (np.arange(len(human)) + 0.5) / fps
    speaking = np.array([any(w.start <= x < w.end for w in ex.words or []) for x in t])
    frames_at = [int(np.nanargmin(np.where(speaking, human, np.inf))), int(np.nanargmax(np.where(speaking, human, -1)))]
    frames_at += [int(len(human) * 0.25), int(len(human) * 0.6)]
    frames_at = sorted(set(frames_at))
    video: dict[int, np.ndarray] = {}
    lines = [json.loads(line) for line in (args.dataset / "manifest.jsonl").read_text().splitlines() if line.strip()]
    source = Path(next(line["source"] for line in lines if line["id"] == ex.id))
    for i, (_, img) in enumerate(iter_frames(source)):
        if i in frames_at:
            video[i] = img
    cam = Camera(target=(0.0, -0.05, 0.06), distance=0.32, yaw_deg=0.0, pitch_deg=0.0)

    rows = 3 if rendered is not None else 2
    fig = plt.figure(figsize=(12, 3.1 * rows + 3.2))
    grid = fig.add_gridspec(rows + 1, len(frames_at), height_ratios=[1] * rows + [1.3])
    for col, f in enumerate(frames_at):
        ax = fig.add_subplot(grid[0, col])
        ax.imshow(video[f])
        lm = track.landmarks[f]
        ax.scatter(lm[list(LIPS), 0], lm[list(LIPS), 1], s=3, c="#e8453c")
        x0, y0 = np.nanmean(lm[list(LIPS), :2], axis=0)
        ax.set_xlim(x0 - 70, x0 + 70)
        ax.set_ylim(y0 + 55, y0 - 55)
        ax.set_title(f"video, frame {f} ({f / fps:.2f} s)", fontsize=9)
        ax.axis("off")
        poses = [("targets", target[f])] + ([("model", rendered[f])] if rendered is not None else [])
        for row, (label, w) in enumerate(poses, start=1):
            ax = fig.add_subplot(grid[row, col])
            named = {n: float(v) for n, v in zip(template.basis_names, np.nan_to_num(w), strict=True)}
            ax.imshow(render_template(template, named, cam, (320, 320)))
            ax.set_title(f"default head: {label}", fontsize=9)
            ax.axis("off")
    ax = fig.add_subplot(grid[rows, :])
    scale = np.nanmax(human)
    ax.plot(t, human / scale, color="black", lw=2.2, label="speaker (tracked)")
    for name, curve in curves.items():
        ax.plot(t[: len(curve)], curve / max(curve.max(), 1e-9), lw=1.3, label=name)
    for w in ex.words or []:
        ax.text(0.5 * (w.start + w.end), -0.12, w.word, ha="center", va="top", fontsize=9)
    for f in frames_at:
        ax.axvline((f + 0.5) / fps, color="#999", lw=0.6, ls=":")
    ax.set_ylim(-0.25, 1.08)
    ax.set_xlim(0, t[-1])
    ax.set_xlabel("seconds")
    ax.set_ylabel("lip opening (each curve / its max)")
    ax.legend(loc="upper right", fontsize=8, ncol=3)
    ax.set_title(f"{ex.id}: {ex.transcript!r} (held out)", fontsize=10)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=90)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
