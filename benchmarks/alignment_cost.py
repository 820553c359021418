"""What forced alignment costs and where it puts the boundaries: pocketsphinx's two-pass decoder against the numpy
aligner that replaced it (same acoustic model), side by side in one run.

    .venv/bin/python benchmarks/alignment_cost.py [--corpus-step 12] --write docs/benchmarks.md   # a few minutes

On the real clips of ../shared/speech and every Nth clip of ../shared/corpus, each with its transcript:

- **pocketsphinx** (the aligner before): the word search (``set_align_text``) then the phone/state search
  (``set_alignment``) with ``-topn 2``, as ``alignment.py`` ran them;
- **numpy**: ``alignment.align`` (coarse stage, then the banded exact search), and ``alignment.phones_for_words``
  given the words it found (their times rounded to 1 ms); and ``align`` with the band switched off, to show what
  the band costs in agreement.

CPU is the calling thread's CPU time (``time.thread_time``) per second of audio, after a warm-up, with BLAS on one
thread (as the service runs it). Boundaries: phone starts of the numpy aligner against pocketsphinx's (ms), over
the clips where both chose the same phones and pauses (another pronunciation or pause is counted, not measured);
word edges over every clip. Fit: the per-frame score gap ``alignment.MIN_FIT_PER_FRAME`` is a threshold on, for
each clip with its own transcript and with another clip's. ``--write`` replaces the section "Forced alignment:
CPU and boundaries" of that file and writes docs/results/alignment_cost.json.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy loads: the service's workers run one thread

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rest_common import ROOT, machine, publish, results_note  # noqa: E402

from speechmesh import alignment as A  # noqa: E402
from speechmesh.audio import decode_audio  # noqa: E402
from speechmesh.pronunciations import pronounce  # noqa: E402
from speechmesh.words import Word  # noqa: E402

TITLE = "Forced alignment: CPU and boundaries"
RESULTS = "alignment_cost"
SHARED = ROOT.parent / "shared"


def clips(corpus_step: int) -> list[tuple[str, object, str]]:
    out = []
    for folder, step in (("speech", 1), ("corpus", corpus_step)):
        with open(SHARED / folder / "manifest.tsv", newline="") as f:
            rows = list(csv.DictReader(f, delimiter="\t"))[::step]
        out += [(r["file"], decode_audio(SHARED / folder / r["file"]), r["transcript"]) for r in rows]
    return out


def timed(fn, *args, **kwargs):
    t0 = time.thread_time()
    out = fn(*args, **kwargs)
    return out, time.thread_time() - t0


class Pocketsphinx:
    """The two-pass alignment ``alignment.py`` ran before, on one decoder."""

    def __init__(self) -> None:
        import pocketsphinx

        pocketsphinx.set_loglevel("FATAL")
        self.dec = pocketsphinx.Decoder(lm=None, bestpath=False, loglevel="FATAL", topn=2)

    def align(self, pcm: bytes, words: list[str]) -> list[tuple[str, int, int, list[tuple[str, int]]]] | None:
        """(word, start frame, frames, [(phone, start frame)]) with pauses as "<sil>", or None (lost the path)."""
        dec = self.dec
        for word in words:
            if not dec.lookup_word(word):  # a guessed pronunciation, as the old aligner added them
                dec.add_word(word, " ".join(pronounce(word)), True)
        dec.set_align_text(" ".join(words))
        for second in (False, True):
            if second:
                dec.set_alignment()
            dec.reinit_feat()
            dec.start_utt()
            dec.process_raw(pcm, full_utt=True)
            dec.end_utt()
            if not second and dec.hyp() is None:
                return None
        alignment = dec.get_alignment()
        return [(w.name, int(w.start), int(w.duration), [(p.name, int(p.start)) for p in w]) for w in alignment]


def sequence(aligned: list[tuple[str, int, int, list[tuple[str, int]]]]) -> list[tuple[str, int]]:
    """(phone, start frame) of every phone, a pause as one "SIL"."""
    out = []
    for name, start, _, phones in aligned:
        out += [("SIL", start)] if name.startswith("<") else phones
    return out


def numpy_sequence(result: A.Alignment, n_frames: int) -> list[tuple[str, int]]:
    """The same for an ``Alignment``: a gap between phones is a pause."""
    out, end = [], 0
    for p in result.phones:
        start = round(p.start / A.FRAME_S)
        if start > end:
            out.append(("SIL", end))
        out.append((p.phone, start))
        end = round(p.end / A.FRAME_S)
    if result.phones and end < n_frames - 1:
        out.append(("SIL", end))
    return out


def stats(values: list[float]) -> dict:
    if not values:
        return {"n": 0}
    v = np.asarray(values)
    return {"n": len(v), "p50": round(float(np.percentile(v, 50)), 1), "p95": round(float(np.percentile(v, 95)), 1),
            "max": round(float(v.max()), 1), "mean": round(float(v.mean()), 2)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--corpus-step", type=int, default=12, help="every Nth clip of ../shared/corpus")
    p.add_argument("--write", type=Path, help="replace the section in this markdown file (docs/benchmarks.md)")
    args = p.parse_args(argv)

    data = clips(args.corpus_step)
    ps = Pocketsphinx()
    first = data[0]
    A.align(first[1], first[2])  # warm-up: the model files, the dictionary
    ps.align(A._pcm16(first[1]).tobytes(), [w.word for w in A.align(first[1], first[2]).words])

    cpu = {"pocketsphinx": 0.0, "numpy": 0.0, "numpy_unbanded": 0.0, "numpy_caller_words": 0.0}
    phone_diffs: dict[str, list[float]] = {"numpy": [], "numpy_unbanded": []}
    word_diffs: dict[str, list[float]] = {"numpy": [], "numpy_unbanded": []}
    same = {"numpy": 0, "numpy_unbanded": 0}
    inside_words: list[float] = []
    fit_own, fit_other = [], []
    seconds = 0.0
    compared = 0
    for k, (_name, audio, transcript) in enumerate(data):
        mine, t_np = timed(A.align, audio, transcript)
        if not mine.ok:
            print(f"  {_name}: {mine.message}", file=sys.stderr)
            continue
        pcm = A._pcm16(audio)
        n_frames = len(pcm) // 160
        words = [w.word for w in mine.words]
        ref, t_ps = timed(ps.align, pcm.tobytes(), words)
        band = A.BAND_FRAMES
        A.BAND_FRAMES = 10**6
        try:
            unbanded, t_unbanded = timed(A.align, audio, transcript)
        finally:
            A.BAND_FRAMES = band
        caller = [Word(w.word, round(w.start, 3), round(w.end, 3)) for w in mine.words]
        caller_phones, t_caller = timed(A.phones_for_words, audio, caller)
        seconds += audio.duration
        cpu["pocketsphinx"] += t_ps
        cpu["numpy"] += t_np
        cpu["numpy_unbanded"] += t_unbanded
        cpu["numpy_caller_words"] += t_caller
        fit_own.append(mine.fit)
        other = A.align(audio, data[(k + len(data) // 2) % len(data)][2])
        fit_other.append(other.fit if other.fit is not None else _fit_in(other.message))
        inside_words += [abs(a.start - b.start) * 1000 for a, b in zip(caller_phones, mine.phones, strict=False)
                         if a.phone == b.phone and a.word_index == b.word_index]  # fmt: skip
        if ref is None:
            continue
        compared += 1
        ref_words = [w for w in ref if not w[0].startswith("<")]
        want = sequence(ref)
        for label, result in (("numpy", mine), ("numpy_unbanded", unbanded)):
            for (_, start, frames, _), w in zip(ref_words, result.words, strict=False):
                word_diffs[label] += [abs(start * 10 - w.start * 1000), abs((start + frames) * 10 - w.end * 1000)]
            got = numpy_sequence(result, n_frames)
            if [ph for ph, _ in got] == [ph for ph, _ in want]:
                same[label] += 1
                phone_diffs[label] += [abs(a - b) * 10.0 for (_, a), (_, b) in zip(got, want, strict=True)]
    long_clip = _long_clip(ps)
    report = {
        "machine": machine(),
        "clips": len(data),
        "corpus_step": args.corpus_step,
        "compared": compared,
        "audio_seconds": round(seconds, 1),
        "cpu_ms_per_audio_s": {k: round(1000 * v / seconds, 2) for k, v in cpu.items()},
        "same_phones_and_pauses": same,
        "phone_starts_ms": {k: stats(v) for k, v in phone_diffs.items()},
        "word_edges_ms": {k: stats(v) for k, v in word_diffs.items()},
        "caller_words_phone_starts_ms": stats(inside_words),
        "fit": {
            "threshold": A.MIN_FIT_PER_FRAME,
            "own_transcript_min": round(float(np.min(fit_own)), 2),
            "own_transcript_median": round(float(np.median(fit_own)), 2),
            "other_transcript_max": round(float(np.nanmax(fit_other)), 2),
            "other_transcript_median": round(float(np.nanmedian(fit_other)), 2),
        },
        "band_frames": A.BAND_FRAMES,
        "long_clip": long_clip,
    }
    print(report)
    publish(args.write, TITLE, render(report), report, RESULTS)
    return 0


def _long_clip(ps: Pocketsphinx, seconds: float = 110.0) -> dict:
    """One long request: ../shared/corpus clips end to end (about ``seconds``) with their transcripts joined."""
    from speechmesh.audio import Audio

    with open(SHARED / "corpus" / "manifest.tsv", newline="") as f:
        rows = list(csv.DictReader(f, delimiter="\t"))
    parts, text, total = [], [], 0.0
    for r in rows:
        audio = decode_audio(SHARED / "corpus" / r["file"])
        parts.append(audio.samples)
        text.append(r["transcript"])
        total += audio.duration
        if total >= seconds:
            break
    audio = Audio(np.concatenate(parts).astype(np.float32), 16000)
    mine, t_np = timed(A.align, audio, " ".join(text))
    words = [w.word for w in mine.words]
    _, t_ps = timed(ps.align, A._pcm16(audio).tobytes(), words)
    return {"audio_seconds": round(audio.duration, 1), "words": len(words), "aligned": mine.ok,
            "cpu_ms_per_audio_s": {"pocketsphinx": round(1000 * t_ps / audio.duration, 2),
                                   "numpy": round(1000 * t_np / audio.duration, 2)}}  # fmt: skip


def _fit_in(message: str) -> float:
    """The fit a failed alignment's message reports, nan if it failed for another reason."""
    if "fit " not in message:
        return float("nan")
    return float(message.split("fit ", 1)[1].split(" ", 1)[0])


def render(r: dict) -> str:
    c, p, w, s, f = (
        r["cpu_ms_per_audio_s"],
        r["phone_starts_ms"],
        r["word_edges_ms"],
        r["same_phones_and_pauses"],
        r["fit"],
    )

    def b(x: dict) -> str:
        return f"{x.get('p50')} / {x.get('p95')} / {x.get('max')}" if x.get("n") else "–"

    n = r["compared"]
    lc = r["long_clip"]
    lines = [
        f"## {TITLE}",
        "",
        f"pocketsphinx's two-pass alignment (the aligner before, word search then phone/state search, `-topn 2`) "
        f"against the numpy aligner that replaced it (`alignment.py`: the same acoustic model, one exact search), "
        f"on {r['clips']} real clips ({r['audio_seconds']} s: ../shared/speech and every {r['corpus_step']}th clip of "
        "../shared/corpus), each with its transcript, and one long request (corpus clips end to end). CPU: the thread's CPU time per second of audio, BLAS on one "
        "thread. Boundaries against pocketsphinx's (ms, p50 / p95 / max): phone starts over the clips where both "
        "chose the same phones and pauses, word edges over every clip. "
        f"Machine: {r['machine']}. Command: `.venv/bin/python benchmarks/alignment_cost.py --write "
        f"docs/benchmarks.md`; {results_note(RESULTS)}.",
        "",
        "| aligner | CPU (ms per audio s) | clips with the same phones and pauses | phone starts | word edges |",
        "|---|---:|---:|---:|---:|",
        f"| pocketsphinx, two passes | {c['pocketsphinx']} | – | – | – |",
        f"| numpy, banded (as served) | {c['numpy']} | {s['numpy']} of {n} | {b(p['numpy'])} | {b(w['numpy'])} |",
        f"| numpy, no band | {c['numpy_unbanded']} | {s['numpy_unbanded']} of {n} | {b(p['numpy_unbanded'])} | "
        f"{b(w['numpy_unbanded'])} |",
        f"| numpy, caller word timestamps (`phones_for_words`) | {c['numpy_caller_words']} | – | "
        f"{b(r['caller_words_phone_starts_ms'])} (against the transcript's) | (the caller's, kept) |",
        f"| one long request ({lc['audio_seconds']} s, {lc['words']} words), pocketsphinx / numpy | "
        f"{lc['cpu_ms_per_audio_s']['pocketsphinx']} / {lc['cpu_ms_per_audio_s']['numpy']} | – | – | – |",
        "",
        f"Fit per frame (the mismatch check, threshold {f['threshold']}): own transcript min {f['own_transcript_min']}, "
        f"median {f['own_transcript_median']}; another clip's transcript max {f['other_transcript_max']}, median "
        f"{f['other_transcript_median']}.",
        "",
        "Where the time goes: pocketsphinx scores Gaussians frame by frame in scalar C, twice (its state pass needs "
        "the word pass's result). The numpy aligner scores a whole utterance in matrix products, every third frame "
        f"first to find roughly where each word is, then only the frames within {r['band_frames']} of that; its "
        "front end (pocketsphinx's, noise removal included), the two searches and the scoring each take a few "
        "milliseconds per audio second.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
