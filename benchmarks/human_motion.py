"""Every system's lip motion against a real speaker's, on the held-out clips of an imported video dataset.

    .venv/bin/python benchmarks/human_motion.py --dataset DATA/grid_s1 --model default=service/speechmesh/models/default \\
        --style s1 --teacher-style neutral --json docs/results/human_motion.json

DATA/grid_s1 is what ``speechmesh import-video`` wrote (``--split-every 10``: every tenth clip is ``test``,
never trained on or used to pick a checkpoint). For each ``test`` clip, each system's lip opening on the
default head (``lipsync_metrics.lip_gap``) is compared with the tracked human inner-lip opening (MediaPipe
landmarks 13–14 over the eye-corner distance 33–263, at the model's frame rate), over speaking frames (inside
a word of the clip's alignment) whose face was tracked:

- ``r``: Pearson r at lag 0 (mean over clips); ``best_r`` and ``best_lag``: the lag in −2…2 frames whose mean
  r is highest (positive: the system moves later than the human);
- ``bilabial``: of the P/B/M phones where the human's lips shut (``lipsync_metrics.shut_at_bilabials``), the
  share where the system's shut too.

Systems: for each model NAME, ``NAME`` as served (lips shut over aligned bilabials) in the real-face style
(``--style``), ``NAME/raw`` (the network alone), the same two in a style learned only from the teacher
(``--teacher-style``), ``NAME/audio-only`` (no words: the text branch blanked); ``teacher`` (the procedural
rig); ``loudness`` (the RMS envelope, a floor); ``ridge`` (ridge regression from 5 mel frames, fitted on up to
400 ``train`` clips: the linear baseline); and ``targets/METHOD``: the training targets of each method of
``speechmesh.video.targets`` (what the importer can give the model at best). Word timings are the dataset's
(caller words); phones come from aligning inside them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from speechmesh.audio import decode_audio, loudness_envelope, mel_features
from speechmesh.datasets import load_dataset
from speechmesh.face.default import default_template
from speechmesh.lipsync_metrics import (
    bilabial_agreement,
    lagged_correlation,
    lip_gap,
    shut_at_bilabials,
    speaking_mask,
)
from speechmesh.pipeline import AnimateRequest, Pipeline, PipelineSettings

LAGS = (-2, -1, 0, 1, 2)


def ridge_baseline(train, fps: float, max_clips: int = 400, context: int = 2, alpha: float = 10.0):
    """A linear model from 2·context+1 mel frames to the human opening; returns predict(audio) -> (T,)."""
    xs, ys = [], []
    for ex in train[:max_clips]:
        mel = mel_features(decode_audio(ex.audio_path), fps)
        human = np.load(ex.audio_path.parent.parent / "opening" / f"{ex.id}.npy")
        n = min(len(mel), len(human))
        x, y = stack(mel[:n], context), human[:n]
        ok = np.isfinite(y)
        xs.append(x[ok])
        ys.append(y[ok])
    x, y = np.concatenate(xs), np.concatenate(ys)
    mu, sd = x.mean(0), x.std(0) + 1e-6
    z = np.hstack([(x - mu) / sd, np.ones((len(x), 1))])
    w = np.linalg.solve(z.T @ z + alpha * np.eye(z.shape[1]), z.T @ y)

    def predict(audio) -> np.ndarray:
        mel = mel_features(audio, fps)
        z = np.hstack([(stack(mel, context) - mu) / sd, np.ones((len(mel), 1))])
        return z @ w

    return predict, len(xs)


def stack(mel: np.ndarray, context: int) -> np.ndarray:
    padded = np.pad(mel, ((context, context), (0, 0)), mode="edge")
    return np.hstack([padded[i : i + len(mel)] for i in range(2 * context + 1)])


def target_methods(dataset, test) -> dict[str, dict[str, np.ndarray]]:
    """For each target method, each test clip's targets (ARKit columns) from its stored track."""
    from speechmesh.video import targets
    from speechmesh.video.importer import clip_targets, match_subject
    from speechmesh.video.tracker import Track

    root = dataset.root
    template = default_template()
    match = match_subject([Track.load(root / "tracks" / f"{e.id}.npz") for e in dataset.split("train")], template)
    out: dict[str, dict[str, np.ndarray]] = {}
    for method in targets.TARGET_METHODS:
        out[method] = {}
        for ex in test:
            track = Track.load(root / "tracks" / f"{ex.id}.npz")
            n = len(np.load(root / "opening" / f"{ex.id}.npy"))
            w, _ = clip_targets(track, match.rest, template, match.correspondence, method, n, dataset_fps(dataset),
                                match.rest_cut, words=ex.words)  # fmt: skip
            out[method][ex.id] = targets.to_arkit(w, template.basis_names)
    return out


def dataset_fps(dataset) -> float:
    return float(dataset.examples[0].target_fps)


def summarise(rows: list[dict]) -> dict:
    r_by_lag = {lag: float(np.nanmean([row["r"][lag] for row in rows])) for lag in LAGS}
    best = max(LAGS, key=lambda lag: (r_by_lag[lag], -abs(lag)))
    sys_shut = np.concatenate([row["system_shut"] for row in rows])
    human_shut = np.concatenate([row["human_shut"] for row in rows])
    agreement, n = bilabial_agreement(sys_shut, human_shut)
    return {"r": round(r_by_lag[0], 4), "best_r": round(r_by_lag[best], 4), "best_lag": best,
            "bilabial": round(agreement, 4), "bilabials_human_shut": n,
            "r_by_lag": {str(k): round(v, 4) for k, v in r_by_lag.items()}}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True, type=Path, help="a folder written by speechmesh import-video")
    p.add_argument("--split", default="test")
    p.add_argument("--model", action="append", default=[], help="NAME=MODEL_DIR (repeatable)")
    p.add_argument("--style", help="the real-face style (the dataset's subject, when the model has it)")
    p.add_argument("--teacher-style", default="neutral", help="a style learned only from the teacher")
    p.add_argument("--limit", type=int, default=0, help="at most this many clips (0: all)")
    p.add_argument("--json", type=Path)
    p.add_argument("--write", type=Path, help="replace the table's section in this Markdown file (docs/benchmarks.md)")
    args = p.parse_args(argv)

    dataset = load_dataset(f"manifest:{args.dataset}")
    test = dataset.split(args.split)[: args.limit or None]
    fps = dataset_fps(dataset)
    template = default_template()

    # system -> (pipeline, backend, style, words?)
    systems: dict[str, tuple[Pipeline, str, str | None, bool]] = {}
    procedural = Pipeline(PipelineSettings(model_dir=Path("/nonexistent"), engine="torch"))
    systems["teacher"] = (procedural, "procedural", None, True)
    for spec in args.model:
        name, _, path = spec.partition("=")
        served = Pipeline(PipelineSettings(model_dir=Path(path), engine="onnx"))
        raw = Pipeline(PipelineSettings(model_dir=Path(path), engine="onnx", close_bilabials=False))
        styles = served.styles()
        real = args.style if args.style in styles else None
        if real:
            systems[name] = (served, "model", real, True)
            systems[f"{name}/raw"] = (raw, "model", real, True)
        systems[f"{name}/teacher-style"] = (served, "model", args.teacher_style, True)
        systems[f"{name}/teacher-style/raw"] = (raw, "model", args.teacher_style, True)
        systems[f"{name}/audio-only"] = (raw, "model", real or args.teacher_style, False)
    ridge, ridge_clips = ridge_baseline(dataset.split("train"), fps)
    methods = target_methods(dataset, test)
    names = [*systems, "loudness", "ridge", *(f"targets/{m}" for m in methods)]
    rows: dict[str, list[dict]] = {s: [] for s in names}
    seconds = {s: 0.0 for s in systems}
    for i, ex in enumerate(test):
        audio = decode_audio(ex.audio_path)
        human = np.load(dataset.root / "opening" / f"{ex.id}.npy").astype(np.float64)
        words = ex.words or []
        reference = procedural.prepare(AnimateRequest(audio=audio, words=words, backend="procedural")).features
        n = len(human)
        speaking = speaking_mask(words, n, fps) & np.isfinite(human)
        human_shut = shut_at_bilabials(human, reference.phones, fps, speaking)
        curves: dict[str, np.ndarray] = {}
        for system, (pipe, backend, style, with_words) in systems.items():
            request = AnimateRequest(audio=audio, words=words if with_words else None, style=style, backend=backend,
                                     transcribe=False)  # fmt: skip
            t0 = time.perf_counter()
            animation = pipe.run(request)
            seconds[system] += time.perf_counter() - t0
            curves[system] = lip_gap(animation.weights, template)
        curves["loudness"] = loudness_envelope(audio, fps, window_s=0.04)
        curves["ridge"] = ridge(audio)
        for m, per_clip in methods.items():
            curves[f"targets/{m}"] = lip_gap(np.nan_to_num(per_clip[ex.id]), template)
            curves[f"targets/{m}"][~np.isfinite(per_clip[ex.id]).all(axis=1)] = np.nan
        for system, curve in curves.items():
            curve = np.resize(curve, n) if len(curve) != n else curve
            rows[system].append({
                "clip": ex.id,
                "r": {lag: lagged_correlation(curve, human, speaking, lag) for lag in LAGS},
                "system_shut": shut_at_bilabials(curve, reference.phones, fps, speaking)[human_shut]
                if system != "loudness" else np.zeros(int(human_shut.sum()), bool),
                "human_shut": np.ones(int(human_shut.sum()), bool),
            })  # fmt: skip
        print(f"[{i + 1}/{len(test)}] {ex.id}", file=sys.stderr)

    summary = {s: summarise(r) for s, r in rows.items()}
    audio_seconds = sum(len(np.load(dataset.root / "opening" / f"{e.id}.npy")) for e in test) / fps
    report = {
        "dataset": str(args.dataset), "split": args.split, "clips": len(test), "audio_seconds": round(audio_seconds, 1),
        "real_face_style": args.style, "teacher_style": args.teacher_style, "ridge_train_clips": ridge_clips,
        "target_method": json.loads((dataset.root / "dataset.json").read_text()).get("target_method"),
        "summary": summary,
        "per_clip": {s: [{"clip": r["clip"], "r": round(r["r"][0], 4)} for r in rs] for s, rs in rows.items()},
        "real_time_factor": {s: round(v / max(audio_seconds, 1e-9), 4) for s, v in seconds.items()},
    }  # fmt: skip
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    if args.write:
        from rest_common import machine, write_section

        command = " ".join(["benchmarks/human_motion.py", *argv_or_sys(argv)])
        write_section(args.write, SECTION, table(report, machine(), command), report, "human_motion")
    print(json.dumps({k: v for k, v in report.items() if k != "per_clip"}, indent=2))
    return 0


SECTION = "Real face motion: lip opening against a real speaker"


def argv_or_sys(argv: list[str] | None) -> list[str]:
    return list(argv) if argv is not None else sys.argv[1:]


def table(report: dict, machine: str, command: str) -> str:
    """The Markdown section for docs/benchmarks.md, from a report."""
    from rest_common import results_note

    lines = [
        f"## {SECTION}", "",
        f"{report['clips']} held-out clips ({report['audio_seconds']} s) of `{report['dataset']}` (split "
        f"`{report['split']}`, never trained on): each system's lip opening on the default head against the speaker's "
        "tracked inner-lip opening, over speaking frames. `r`: Pearson r at lag 0; best r within ±2 frames and its lag "
        "(negative: the system moves earlier than the speaker); bilabial: of the "
        f"{next(iter(report['summary'].values()))['bilabials_human_shut']} P/B/M phones where the speaker's lips shut, "
        f"the share where the system's shut too. Real-face style `{report['real_face_style']}`, teacher style "
        f"`{report['teacher_style']}`; the ridge baseline is fitted on {report['ridge_train_clips']} training clips; "
        f"targets are `{report['target_method']}` in the dataset. Machine: {machine}. Command: `{command}`; "
        f"{results_note('human_motion')}.", "",
        "| system | r (lag 0) | best r | lag | bilabial |", "| --- | ---: | ---: | ---: | ---: |",
    ]  # fmt: skip
    for name, s in report["summary"].items():
        bilabial = "–" if name == "loudness" else f"{s['bilabial']:.3f}"
        lines.append(f"| {name} | {s['r']:.3f} | {s['best_r']:.3f} | {s['best_lag']:+d} | {bilabial} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
