"""The aligner's fast first try against its fallback settings: CPU, boundaries and how many clips align.

    .venv/bin/python benchmarks/alignment_settings.py [--corpus-step 6] --json docs/results/alignment_settings.json

On the real clips of ../shared/speech and every Nth clip of ../shared/corpus, each with its transcript:

- CPU seconds per audio second (process time, so other load on the machine matters less than for wall time) of
  the two-pass forced alignment with ``alignment._FAST`` (the first try) and with ``alignment._WIDE_BEAMS`` and
  pocketsphinx's default Gaussians (the fallback, which was the only setting before);
- how far the phone boundaries of the two differ (mean, 95th percentile, max, in ms), over clips whose phone
  sequences are the same, and how many clips chose another pronunciation variant or pause, or lost the path;
- how many clips ``alignment.align`` aligns with each as its first try, and their mean fit per frame.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import time
from pathlib import Path

import numpy as np

from speechmesh import alignment as A
from speechmesh.audio import decode_audio
from speechmesh.text import normalise_transcript

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def clips(corpus_step: int) -> list[tuple[object, str]]:
    out = []
    for folder, step in (("speech", 1), ("corpus", corpus_step)):
        with open(SHARED / folder / "manifest.tsv", newline="") as f:
            rows = list(csv.DictReader(f, delimiter="\t"))[::step]
        out += [(decode_audio(SHARED / folder / r["file"]), r["transcript"]) for r in rows]
    return out


def phone_passes(decoder, pcm: bytes, tokens: list[str]) -> list[tuple[str, int]] | None:
    """The aligner's two passes on one decoder: (phone, start frame) of every aligned phone."""
    decoder.set_align_text(" ".join(tokens))
    for second in (False, True):
        if second:
            decoder.set_alignment()
        decoder.reinit_feat()
        decoder.start_utt()
        decoder.process_raw(pcm, full_utt=True)
        decoder.end_utt()
        if not second and decoder.hyp() is None:
            return None
    return [(p.name, int(p.start)) for w in decoder.get_alignment() for p in w]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--corpus-step", type=int, default=6, help="every Nth clip of ../shared/corpus")
    p.add_argument("--json", type=Path, help="write the results here (docs/results/alignment_settings.json)")
    args = p.parse_args(argv)
    import pocketsphinx

    pocketsphinx.set_loglevel("FATAL")
    data = clips(args.corpus_step)
    audio_s = sum(a.duration for a, _ in data)
    words = A._decoders()
    prepared = []
    for audio, text in data:
        tokens = [t for t in normalise_transcript(text) if words.ensure_word(t) != "missing"]
        prepared.append((A._pcm16(audio)[0].tobytes(), tokens))
    settings = {"fast first try": A._FAST, "fallback": A._WIDE_BEAMS}
    phones: dict[str, list] = {}
    report: dict = {"clips": len(data), "corpus_step": args.corpus_step, "audio_seconds": round(audio_s, 1),
                    "load_average": [round(x, 1) for x in os.getloadavg()], "cpu_s_per_audio_s": {}, "align": {}}  # fmt: skip
    for name, config in settings.items():
        decoder = pocketsphinx.Decoder(lm=None, bestpath=False, loglevel="FATAL", **config)
        for word, pron in words.added.items():
            decoder.add_word(word, " ".join(pron), True)
        t0 = time.process_time()
        phones[name] = [phone_passes(decoder, pcm, tokens) for pcm, tokens in prepared]
        report["cpu_s_per_audio_s"][name] = round((time.process_time() - t0) / audio_s, 4)
        print(f"{name}: {report['cpu_s_per_audio_s'][name]:.4f} CPU s per audio s")
    diffs, variants, lost = [], 0, 0
    for a, b in zip(*phones.values(), strict=True):
        if a is None or b is None:  # align() would go on to the fallback
            lost += 1
        elif [x[0] for x in a] != [x[0] for x in b]:  # another pronunciation variant, or an optional pause
            variants += 1
        else:
            diffs += [abs(x[1] - y[1]) * 10 for x, y in zip(a, b, strict=True)]  # 10 ms frames
    print(f"phone boundaries: mean {np.mean(diffs):.1f} ms, p95 {np.percentile(diffs, 95):.0f} ms, max "
          f"{max(diffs):.0f} ms over the {len(data) - variants - lost} clips with the same phones; {variants} chose "
          f"another pronunciation variant or pause, {lost} lost the path")  # fmt: skip
    report["boundaries_ms"] = {"mean": round(float(np.mean(diffs)), 1), "p95": round(float(np.percentile(diffs, 95))),
                               "max": round(max(diffs))}  # fmt: skip
    report |= {"same_phones": len(data) - variants - lost, "other_variant_or_pause": variants, "lost_path": lost}
    fast = A._FAST
    for name, first in (("fast first try", fast), ("fallback settings first", A._WIDE_BEAMS)):
        A._FAST = first
        A._local.__dict__.clear()  # new decoders with these settings
        results = [A.align(audio, text) for audio, text in data]
        fits = [r.fit for r in results if r.ok]
        print(f"align() with the {name}: {len(fits)}/{len(data)} clips aligned, mean fit {np.mean(fits):.2f}")
        report["align"][name] = {"aligned": len(fits), "mean_fit": round(float(np.mean(fits)), 2)}
    A._FAST = fast
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
