"""Read-speech norms of auto mode's arousal cues (speechmesh.emotion_auto.VOICE_NORMS), from the real corpus.

Every ``--every``-th clip of ../shared/corpus (read English speech, 275 speakers: LibriSpeech, LJ Speech, VCTK),
aligned with its transcript, split into phrases as auto mode splits them; for each cue the median and the robust
spread (1.4826 × the median absolute deviation) over all phrases. These are what ``VOICE_NORMS`` holds, so that
read speech sits near arousal 0 and a voice is aroused or calm relative to how people read aloud.

    PYTHONPATH=service python benchmarks/emotion_calibration.py [--every 3] [--write docs/emotion.md]
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))
from rest_common import machine, publish, results_note  # noqa: E402

from shared_data import CORPUS  # noqa: E402

TITLE = "Auto mode: read-speech norms of the arousal cues"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--every", type=int, default=3, help="take every N-th clip of the corpus")
    ap.add_argument("--write", type=Path, help="Markdown file to put the section in (docs/emotion.md)")
    args = ap.parse_args()

    from speechmesh.audio import decode_audio
    from speechmesh.emotion_auto import VOICE_NORMS, phrase_spans, voice_cues
    from speechmesh.features import extract_features

    rows = list(csv.DictReader((CORPUS / "manifest.tsv").open(), delimiter="\t"))[:: args.every]
    cues: dict[str, list[float]] = {name: [] for name in VOICE_NORMS}
    for i, row in enumerate(rows):
        audio = decode_audio(CORPUS / row["file"])
        f = extract_features(audio, fps=25.0, text=row["transcript"], word_vectors=False)
        for phrase in voice_cues(audio, f.phones, phrase_spans(f.words, audio.duration), f.mel, 25.0):
            for name, value in phrase.items():
                if np.isfinite(value):
                    cues[name].append(value)
        print(f"\r{i + 1}/{len(rows)} clips", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    norms = {}
    for name, values in cues.items():
        x = np.array(values)
        median = float(np.median(x))
        norms[name] = {"median": round(median, 2), "spread": round(float(1.4826 * np.median(np.abs(x - median))), 2),
                       "phrases": len(x)}  # fmt: skip
    results = {"clips": len(rows), "every": args.every, "machine": machine(), "norms": norms,
               "in_code": {k: list(v) for k, v in VOICE_NORMS.items()}}  # fmt: skip
    lines = [
        f"## {TITLE}",
        "",
        f"`PYTHONPATH=service python benchmarks/emotion_calibration.py --every {args.every} --write docs/emotion.md`: "
        f"{len(rows)} clips of the real corpus, each aligned with its transcript and split into phrases as auto mode "
        f"splits them; {results_note('emotion_calibration')}. `emotion_auto.VOICE_NORMS` holds these, rounded.",
        "",
        "| cue | median | spread (1.4826 × MAD) | phrases |",
        "|---|---|---|---|",
        *(f"| {k} | {v['median']} | {v['spread']} | {v['phrases']} |" for k, v in norms.items()),
        "",
    ]
    publish(args.write, TITLE, "\n".join(lines), results, "emotion_calibration")


if __name__ == "__main__":
    main()
