"""Auto mode on one sentence said in several emotions by the same voice: does the face follow the voice?

Audio only (no transcript, no recognition), so the words cannot move it: for each group (one voice saying one
sentence in each emotion) the served model animates every take with ``emotion=auto`` and with ``emotion=neutral``
(the model's behaviour before auto mode), and each take's **expression activity** is the mean over frames of the
summed upper-face and lip-corner channels (``ACTIVITY``). The **relative spread** of a group is (most − least
active take) / the mean take; the table gives its mean over groups, and each emotion's mean activity.

The takes come from ``--acted DIR``, a folder of acted speech named as CREMA-D names it
(``ACTOR_SENTENCE_EMOTION_LEVEL.wav``, EMOTION one of ANG, DIS, FEA, HAP, NEU, SAD), or, without one, from
espeak-ng: four voices saying three sentences with each emotion's prosody (rate, pitch and pitch range, after
Murray and Arnott's 1993 review of vocal emotion), synthetic, and without the vocal effort and loudness changes
of a real voice.

    PYTHONPATH=service python benchmarks/emotion_auto.py [--acted DIR] [--write docs/emotion.md]
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from rest_common import machine, publish, results_note  # noqa: E402

TITLE = "Auto mode: one sentence in several emotions"
ACTIVITY = ("browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight", "eyeSquintLeft",
            "eyeSquintRight", "eyeWideLeft", "eyeWideRight", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft",
            "noseSneerRight", "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
            "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight", "mouthPressLeft",
            "mouthPressRight")  # fmt: skip
CREMA = {"ANG": "anger", "DIS": "disgust", "FEA": "fear", "HAP": "joy", "NEU": "neutral", "SAD": "sadness"}
HIGH_AROUSAL, LOW_AROUSAL = ("anger", "fear", "joy"), ("neutral", "sadness")
# espeak-ng SSML prosody per emotion: (rate, pitch, range), relative to its default voice.
PROSODY = {"neutral": ("100%", "+0%", "150%"), "anger": ("110%", "+20%", "200%"), "joy": ("105%", "+30%", "200%"),
           "fear": ("130%", "+40%", "170%"), "sadness": ("85%", "-10%", "80%"), "disgust": ("80%", "-15%", "120%")}  # fmt: skip
VOICES = ("en-us", "en", "en-gb-x-rp", "en-us+f3")
SENTENCES = ("The meeting starts at nine tomorrow morning.", "I put the books back on the shelf by the door.",
             "We are going to drive to the coast on Sunday.")  # fmt: skip


def acted_groups(folder: Path) -> dict[str, dict[str, Path]]:
    """(actor, sentence) → emotion → the take (the first of its levels)."""
    groups: dict[str, dict[str, Path]] = defaultdict(dict)
    for path in sorted(folder.glob("*.wav")):
        m = re.fullmatch(r"([^_]+)_([^_]+)_([A-Z]{3})_[^_]+", path.stem)
        if m and m.group(3) in CREMA:
            groups[f"{m.group(1)}_{m.group(2)}"].setdefault(CREMA[m.group(3)], path)
    return {k: v for k, v in groups.items() if len(v) >= 2}


def espeak_groups(out: Path) -> dict[str, dict[str, Path]]:
    groups: dict[str, dict[str, Path]] = {}
    for v, voice in enumerate(VOICES):
        for s, sentence in enumerate(SENTENCES):
            takes = {}
            for emotion, (rate, pitch, span) in PROSODY.items():
                path = out / f"v{v}_s{s}_{emotion}.wav"
                ssml = f'<speak><prosody rate="{rate}" pitch="{pitch}" range="{span}">{sentence}</prosody></speak>'
                subprocess.run(["espeak-ng", "-m", "-v", voice, "-w", str(path), ssml], check=True)
                takes[emotion] = path
            groups[f"{voice}/{s}"] = takes
    return groups


def activity(pipe, path: Path, emotion: str) -> tuple[float, list]:
    from speechmesh.pipeline import AnimateRequest

    result = pipe.run(AnimateRequest(path.read_bytes(), transcribe=False, emotion=emotion))
    cols = [result.weight_names.index(n) for n in ACTIVITY]
    return float(result.weights[:, cols].sum(axis=1).mean()), result.metadata["emotion"]["track"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--acted", type=Path, help="a folder of acted takes named as CREMA-D names them")
    ap.add_argument("--model", type=Path, help="model directory (default: the bundled model)")
    ap.add_argument("--write", type=Path, help="Markdown file to put the section in (docs/emotion.md)")
    args = ap.parse_args()

    from speechmesh.pipeline import Pipeline, PipelineSettings

    pipe = Pipeline(PipelineSettings(model_dir=args.model))
    with tempfile.TemporaryDirectory() as tmp:
        groups = acted_groups(args.acted) if args.acted else espeak_groups(Path(tmp))
        source = (
            f"acted takes in {args.acted}"
            if args.acted
            else f"espeak-ng, {len(VOICES)} voices × {len(SENTENCES)} sentences"
        )
        rows = {mode: defaultdict(list) for mode in ("auto", "neutral")}
        spreads: dict[str, list[float]] = {"auto": [], "neutral": []}
        chosen: dict[str, list] = defaultdict(list)
        for takes in groups.values():
            for mode in ("auto", "neutral"):
                values = {}
                for emotion, path in takes.items():
                    values[emotion], track = activity(pipe, path, mode)
                    rows[mode][emotion].append(values[emotion])
                    if mode == "auto":
                        chosen[emotion].append(track)
                v = np.array(list(values.values()))
                spreads[mode].append(float((v.max() - v.min()) / max(v.mean(), 1e-9)))
    means = {mode: {e: round(float(np.mean(v)), 4) for e, v in r.items()} for mode, r in rows.items()}
    auto = means["auto"]
    ordered = all(auto[h] > auto[lo] for h in HIGH_AROUSAL if h in auto for lo in LOW_AROUSAL if lo in auto)
    results = {"source": source, "groups": len(groups), "machine": machine(), "model": pipe.predictor.card.id,
               "spread": {m: round(float(np.mean(s)), 3) for m, s in spreads.items()}, "activity": means,
               "high_arousal_above_neutral_and_sad": ordered, "targets": {"spread": 0.5},
               "auto_tracks": {e: t[:3] for e, t in chosen.items()}}  # fmt: skip
    emotions = list(auto)
    lines = [
        f"## {TITLE}",
        "",
        f"`PYTHONPATH=service python benchmarks/emotion_auto.py --write docs/emotion.md` on {machine()}: {source}, "
        f"{len(groups)} groups, audio only, model `{results['model']}`; {results_note('emotion_auto')}. Activity: the "
        "mean over frames of the summed upper-face and lip-corner channels; spread: (most − least active take) / "
        "mean take, per group, averaged.",
        "",
        "| emotion= | relative spread (target ≥ 0.5) | " + " | ".join(emotions) + " |",
        "|---|---|" + "---|" * len(emotions),
        *(
            f"| {m} | {results['spread'][m]} | " + " | ".join(str(means[m][e]) for e in emotions) + " |"
            for m in ("neutral", "auto")
        ),  # fmt: skip
        "",
        f"High-arousal takes (anger, fear, joy) more active than neutral and sad under auto: {ordered}.",
        "",
    ]
    publish(args.write, TITLE, "\n".join(lines), results, "emotion_auto")


if __name__ == "__main__":
    main()
