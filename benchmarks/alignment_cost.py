"""What forced alignment costs, with a transcript and with caller word timestamps, old way against new, in one run.

    .venv/bin/python benchmarks/alignment_cost.py [--corpus-step 12] --write docs/benchmarks.md   # a few minutes

On the real clips of ../shared/speech and every Nth clip of ../shared/corpus, each with its transcript:

- transcript: ``alignment.align`` as it was (``REUSE_WORD_SEARCH = False``: a transcript with guessed words is
  searched twice at word level, once with a grammar that may skip them and once to align) and as it is (that one
  search is the alignment's word pass too);
- caller word timestamps: ``alignment.phones_for_words`` with the words the old aligner found (their times rounded
  to 1 ms), as it was (``group_words=0``: the whole clip aligned at once) and as it is (groups of
  ``CALLER_GROUP_WORDS`` words, and of 8, each over its own span); the same for the LibriVox clips of
  ../shared/speech end to end (about 25 s), where aligning the whole clip at once costs most.

CPU is the calling thread's CPU time (``time.thread_time``) per second of audio, after a warm-up that makes the
decoders. Boundaries: how far the new phone boundaries lie from the old ones (ms), over the words whose phones are
the same in both (another pronunciation variant is counted, not measured); for caller words only the boundaries
inside words (the caller's word edges are kept as given, so they always agree). ``--write`` replaces the section
"Forced alignment: CPU and boundaries" of that file and writes docs/results/alignment_cost.json.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rest_common import ROOT, machine, publish, results_note  # noqa: E402

from speechmesh import alignment as A  # noqa: E402
from speechmesh.audio import Audio, decode_audio  # noqa: E402
from speechmesh.words import Word  # noqa: E402

TITLE = "Forced alignment: CPU and boundaries"
RESULTS = "alignment_cost"
SHARED = ROOT.parent / "shared"
GROUPS = sorted({A.CALLER_GROUP_WORDS, 8})  # the default group size and a smaller one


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


def by_word(phones: list) -> dict[int, list]:
    out: dict[int, list] = {}
    for p in phones:
        out.setdefault(p.word_index, []).append(p)
    return out


def compare(new: list, old: list, inner_only: bool) -> tuple[list[float], int, int]:
    """Boundary differences (ms) over words with the same phones; and how many words had the same / other phones."""
    diffs, same, other = [], 0, 0
    a, b = by_word(new), by_word(old)
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k, []), b.get(k, [])
        if [p.phone for p in x] != [p.phone for p in y]:
            other += 1
            continue
        same += 1
        edges = [(p.start, q.start) for p, q in zip(x, y, strict=True)] + [(x[-1].end, y[-1].end)]
        if inner_only:
            edges = edges[1:-1]
        diffs += [abs(u - v) * 1000 for u, v in edges]
    return diffs, same, other


def stats(diffs: list[float]) -> dict:
    if not diffs:
        return {"n": 0}
    return {"n": len(diffs), "p50": round(float(np.percentile(diffs, 50)), 1),
            "p95": round(float(np.percentile(diffs, 95)), 1), "max": round(max(diffs), 1)}  # fmt: skip


def caller_rows(audio, words: list[Word], old: list, groups: list[int]) -> dict:
    """CPU (s) and boundaries inside words of phones_for_words with each group size, against ``old``."""
    out = {}
    for g in groups:
        new, t = timed(A.phones_for_words, audio, words, group_words=g)
        d, s, o = compare(new, old, inner_only=True)
        out[g] = (t, d, s, o)
    return out


def long_clip(data: list) -> tuple[Audio, str]:
    """The LibriVox clips of ../shared/speech end to end (one reader, about 25 s)."""
    parts = [(a, t) for name, a, t in data if name.startswith("librivox")]
    return Audio(np.concatenate([a.samples for a, _ in parts])), " ".join(t for _, t in parts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--corpus-step", type=int, default=12, help="every Nth clip of ../shared/corpus")
    p.add_argument("--write", type=Path, help=f"replace the '## {TITLE}' section of this Markdown file and write "
                   f"docs/results/{RESULTS}.json")  # fmt: skip
    args = p.parse_args(argv)
    data = clips(args.corpus_step)
    A.align(data[0][1], data[0][2])  # warm-up: this thread's decoders
    cpu = {k: 0.0 for k in ("transcript_old", "transcript_new", "caller_old")}
    seconds = {"all": 0.0, "guessed": 0.0}
    guessed_cpu = {"old": 0.0, "new": 0.0}
    diffs: dict[str, list[float]] = {"transcript": []}
    words_same = {"transcript": [0, 0]}
    aligned = with_guesses = 0
    for _name, audio, text in data:
        A.REUSE_WORD_SEARCH = False
        old, t_old = timed(A.align, audio, text)
        A.REUSE_WORD_SEARCH = True
        new, t_new = timed(A.align, audio, text)
        if not (old.ok and new.ok):
            continue
        aligned += 1
        seconds["all"] += audio.duration
        cpu["transcript_old"] += t_old
        cpu["transcript_new"] += t_new
        if old.guessed:
            with_guesses += 1
            seconds["guessed"] += audio.duration
            guessed_cpu["old"] += t_old
            guessed_cpu["new"] += t_new
        d, s, o = compare(new.phones, old.phones, inner_only=False)
        diffs["transcript"] += d
        words_same["transcript"][0] += s
        words_same["transcript"][1] += o
        words = [Word(w.word, round(w.start, 3), round(w.end, 3)) for w in old.words]
        caller_old, c_old = timed(A.phones_for_words, audio, words, group_words=0)
        cpu["caller_old"] += c_old
        for g, (t, d, s, o) in caller_rows(audio, words, caller_old, GROUPS).items():
            cpu[f"caller_groups_of_{g}"] = cpu.get(f"caller_groups_of_{g}", 0.0) + t
            diffs.setdefault(f"caller_groups_of_{g}", []).extend(d)
            words_same.setdefault(f"caller_groups_of_{g}", [0, 0])
            words_same[f"caller_groups_of_{g}"][0] += s
            words_same[f"caller_groups_of_{g}"][1] += o
    audio, text = long_clip(data)
    whole, t_align = timed(A.align, audio, text)
    words = [Word(w.word, round(w.start, 3), round(w.end, 3)) for w in whole.words]
    caller_old, c_old = timed(A.phones_for_words, audio, words, group_words=0)
    long = {"audio_seconds": round(audio.duration, 1), "words": len(words),
            "cpu_ms_per_audio_s": {"transcript_new": round(t_align / audio.duration * 1000, 2),
                                   "caller_old": round(c_old / audio.duration * 1000, 2)},
            "boundaries_ms": {}}  # fmt: skip
    for g, (t, d, _s, _o) in caller_rows(audio, words, caller_old, GROUPS).items():
        long["cpu_ms_per_audio_s"][f"caller_groups_of_{g}"] = round(t / audio.duration * 1000, 2)
        long["boundaries_ms"][f"caller_groups_of_{g}"] = stats(d)
    audio_s = seconds["all"]
    per_s = {k: round(v / audio_s * 1000, 2) for k, v in cpu.items()}  # ms of CPU per audio second
    report = {
        "machine": machine(), "load_average": [round(x, 1) for x in os.getloadavg()],
        "corpus_step": args.corpus_step, "clips": len(data), "aligned": aligned, "audio_seconds": round(audio_s, 1),
        "cpu_ms_per_audio_s": per_s,
        "with_guessed_words": {"clips": with_guesses, "audio_seconds": round(seconds["guessed"], 1),
                               "cpu_ms_per_audio_s": {k: round(v / max(seconds["guessed"], 1e-9) * 1000, 2)
                                                      for k, v in guessed_cpu.items()}},
        "caller_group_words": A.CALLER_GROUP_WORDS, "caller_group_sizes": GROUPS, "long_clip": long,
        "boundaries_ms": {k: stats(v) for k, v in diffs.items()},
        "words_same_phones": {k: v[0] for k, v in words_same.items()},
        "words_other_variant": {k: v[1] for k, v in words_same.items()},
    }  # fmt: skip
    publish(args.write, TITLE, render(report), report, RESULTS)
    return 0


def render(r: dict) -> str:
    c, b, g, lc = r["cpu_ms_per_audio_s"], r["boundaries_ms"], r["with_guessed_words"], r["long_clip"]
    same, other = r["words_same_phones"], r["words_other_variant"]

    def bounds(x: dict) -> str:
        return f"{x.get('p50')} / {x.get('p95')} / {x.get('max')}"

    lines = [
        f"## {TITLE}",
        "",
        f"`alignment.align` (a transcript) and `alignment.phones_for_words` (caller word timestamps), the old way "
        f"and the new, on the {r['aligned']} of {r['clips']} real clips that align ({r['audio_seconds']} s: "
        f"../shared/speech and every {r['corpus_step']}th clip of ../shared/corpus), and on the LibriVox clips of "
        f"../shared/speech end to end ({lc['audio_seconds']} s, {lc['words']} words). CPU: the thread's CPU time per "
        "second of audio. Boundaries: new against old, over the words whose phones are the same in both; for caller "
        "words only the boundaries inside words (the caller's word edges are kept). Transcript, old: a transcript "
        "with guessed words is searched twice at word level; new: once. Caller words, old: the whole clip aligned "
        f"at once; new: N words at a time, each group over its own span (the default N is {r['caller_group_words']})."
        f" Machine: {r['machine']}. Command: `.venv/bin/python benchmarks/alignment_cost.py --write "
        f"docs/benchmarks.md`; {results_note(RESULTS)}.",
        "",
        "| input | old CPU (ms per audio s) | new CPU (ms per audio s) | boundaries new vs old p50 / p95 / max (ms) "
        "| words with the same phones / another variant |",
        "|---|---:|---:|---:|---:|",
        f"| transcript | {c['transcript_old']} | {c['transcript_new']} | {bounds(b['transcript'])} | "
        f"{same['transcript']} / {other['transcript']} |",
        f"| transcript, the {g['clips']} clips with guessed words | {g['cpu_ms_per_audio_s']['old']} | "
        f"{g['cpu_ms_per_audio_s']['new']} | (in the row above) | |",
    ]
    for n in sorted(k for k in c if k.startswith("caller_groups_of_")):
        size = n.rsplit("_", 1)[1]
        lines.append(f"| caller word timestamps, groups of {size} | {c['caller_old']} | {c[n]} | {bounds(b[n])} | "
                     f"{same[n]} / {other[n]} |")  # fmt: skip
    for n in sorted(k for k in lc["cpu_ms_per_audio_s"] if k.startswith("caller_groups_of_")):
        size = n.rsplit("_", 1)[1]
        lines.append(f"| {lc['audio_seconds']} s clip, caller word timestamps, groups of {size} | "
                     f"{lc['cpu_ms_per_audio_s']['caller_old']} | {lc['cpu_ms_per_audio_s'][n]} | "
                     f"{bounds(lc['boundaries_ms'][n])} | |")  # fmt: skip
    lines += [
        "",
        "Where the time goes: pocketsphinx scores the Gaussians of every phone its search holds active, frame by "
        "frame, and that is most of each decode whatever the grammar; the phone/state pass keeps every phone it has "
        "entered active to the end of the audio, so aligning a long clip at once costs more per second than aligning "
        "it in groups. Each decode needs the word-level search before it (pocketsphinx builds the phone pass from "
        "its result), so a transcript still takes two.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
