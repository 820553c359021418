"""Draw one clip's forced alignment, the numpy aligner's over pocketsphinx's two-pass decoder's (same acoustic
model): the waveform, then each aligner's words and phones as labelled bars.

    .venv/bin/python benchmarks/plot_alignment.py [--clip librivox_sense_sensibility_0890.wav] --out docs/images/alignment.png
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from alignment_cost import SHARED, Pocketsphinx  # noqa: E402

from speechmesh import alignment as A  # noqa: E402
from speechmesh.audio import decode_audio  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clip", default="librivox_sense_sensibility_0890.wav", help="a clip of ../shared/speech")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    with open(SHARED / "speech" / "manifest.tsv", newline="") as f:
        row = next(r for r in csv.DictReader(f, delimiter="\t") if r["file"] == args.clip)
    audio = decode_audio(SHARED / "speech" / args.clip)
    mine = A.align(audio, row["transcript"])
    ref = Pocketsphinx().align(A._pcm16(audio).tobytes(), [w.word for w in mine.words]) or []
    theirs_words = [(re.sub(r"\(\d+\)$", "", name), s * 0.01, (s + n) * 0.01) for name, s, n, _ in ref
                    if not name.startswith("<")]  # fmt: skip
    theirs_phones = [
        (ph, a * 0.01, (b * 0.01 if b is not None else (s + n) * 0.01))
        for name, s, n, phones in ref
        if not name.startswith("<")
        for (ph, a), b in zip(phones, [q for _, q in phones[1:]] + [None], strict=True)
    ]
    fig, axes = plt.subplots(3, 1, figsize=(14, 4.6), sharex=True, gridspec_kw={"height_ratios": [1.2, 1, 1]})
    t = np.arange(len(audio.samples)) / audio.sample_rate
    axes[0].plot(t, audio.samples, lw=0.4, color="0.35")
    axes[0].set_yticks([])
    axes[0].set_title(f"{args.clip}: forced alignment of its transcript", fontsize=10, loc="left")
    rows = [
        ("numpy aligner (served)", [(w.word, w.start, w.end) for w in mine.words],
         [(p.phone, p.start, p.end) for p in mine.phones]),
        ("pocketsphinx, two passes", theirs_words, theirs_phones),
    ]  # fmt: skip
    for ax, (label, words, phones) in zip(axes[1:], rows, strict=True):
        for k, (ph, a, b) in enumerate(phones):
            ax.barh(0, b - a, left=a, height=0.8, color=f"C{k % 10}", alpha=0.45, edgecolor="white")
            ax.text((a + b) / 2, 0, ph, ha="center", va="center", fontsize=6)
        for word, a, b in words:
            ax.barh(1, b - a, left=a, height=0.8, color="0.85", edgecolor="0.4")
            ax.text((a + b) / 2, 1, word, ha="center", va="center", fontsize=7)
        ax.set_yticks([0, 1], ["phones", "words"], fontsize=7)
        ax.set_ylabel(label, rotation=0, ha="right", va="center", fontsize=8)
        ax.set_ylim(-0.6, 1.6)
    axes[-1].set_xlabel("seconds")
    axes[-1].set_xlim(0, audio.duration)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
