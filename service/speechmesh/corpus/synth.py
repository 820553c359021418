"""``speechmesh synth``: a synthetic training corpus of teacher-labelled speech, in the manifest layout.

Item *i* of a corpus is a pure function of (seed, i) and the installed voices: sentence *i* of
``generate_sentences``, a voice (a quarter of the items go to festival's voices when installed, the rest to the
espeak-ng voices), a rate and pitch drawn around the sentence's emotion, a split, and augmentation parameters.
Each item is spoken by its engine, given a faint noise floor (``with_noise_floor``), force-aligned on this clean
audio, labelled by the teacher rig in the voice's style (which is also the item's "subject"), augmented
(reverberation, noise, gain; lengths kept, so the clean timings hold) and stored. Items are made in order until the corpus holds ``hours`` of audio; items whose engine
fails or whose alignment is rejected are dropped and counted.

Splits: every voice of a few whole espeak-ng variants (about 6 % of them, chosen from the seed) is held out as
"test_b" (unseen voices); of the other items 5 % go to "val" and 5 % to "test_a" (unseen sentences of seen
voices); the rest are "train".

Resuming: see ``store``. Rerunning with the same arguments redoes nothing; an interrupted run goes on where it
stopped; a larger ``hours`` extends the corpus; the output is the same whatever the number of workers.
"""

from __future__ import annotations

import math
import re
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..audio import Audio, decode_audio
from .augment import augment
from .sentences import Sentence, generate_sentences
from .store import (
    ITEM_DIR,
    TargetMaker,
    blocks,
    check_targets,
    dataset_info,
    default_target_maker,
    finished_record,
    in_fresh_thread,
    item_key,
    item_paths,
    ordered_results,
    remove_item,
    rounded_times,
    shard_of,
    worker_count,
    write_flac,
    write_json,
    write_npy,
    write_text,
)
from .voices import DEFAULT_PITCH, DEFAULT_RATE, SynthesisError, Voice, available_voices, speak

FESTIVAL_SHARE = 0.25
TEST_B_VARIANT_SHARE = 0.06
VAL_SHARE = 0.05
TEST_A_SHARE = 0.05
# Rate factor and pitch offset (espeak-ng pitch units) by emotion: sad speech is slow and low, surprise high, ...
EMOTION_PROSODY: dict[str, tuple[float, int]] = {
    "neutral": (1.0, 0),
    "happy": (1.08, 6),
    "sad": (0.85, -6),
    "angry": (1.1, 3),
    "surprised": (1.05, 10),
    "fearful": (1.12, 4),
}
RATE_JITTER = (0.85, 1.2)
PITCH_JITTER_SD = 8.0
RATE_LIMITS = (110, 260)
PITCH_LIMITS = (15, 85)
CHECKPOINT_EVERY = 500  # items; the manifest is rewritten this often during a long run
# Items are made in blocks, each from a fresh aligner (see store.in_fresh_thread); a block is kept or redone whole.
BLOCK_SIZE = 8
EXPECTED_BLOCK_S = 20.0  # audio a block yields (8 items of about 3 s, some dropped), until measured
NOISE_FLOOR_DBFS = -60.0  # about 40 dB under the engines' speech level, the cleanest augmentation's SNR
ID_PREFIX = "synth"
_ID_RE = re.compile(rf"^{ID_PREFIX}(\d{{6,}})\.(flac|npy|json)$")


@dataclass(frozen=True)
class SynthItem:
    """Everything that determines one item of the corpus."""

    index: int
    sentence: Sentence
    voice: Voice
    rate: int
    pitch: int
    split: str
    augment_seed: int
    fps: float

    @property
    def id(self) -> str:
        return f"{ID_PREFIX}{self.index:06d}"

    @property
    def key(self) -> str:
        return item_key(
            {"sentence": asdict(self.sentence), "voice": asdict(self.voice), "rate": self.rate, "pitch": self.pitch,
             "split": self.split, "augment_seed": self.augment_seed, "fps": self.fps}
        )  # fmt: skip


@dataclass
class SynthSummary:
    """What a run left in ``out_dir`` and what it cost."""

    out_dir: Path
    manifest: Path
    items: int  # rows in the manifest
    audio_seconds: float  # total audio in the manifest
    written: int  # items made by this run
    resumed: int  # items found finished on disk and kept
    failed: int  # items dropped (engine or alignment failure), over the whole corpus
    produced_seconds: float  # audio made by this run
    wall_seconds: float
    splits: dict[str, int] = field(default_factory=dict)
    engines: dict[str, int] = field(default_factory=dict)
    styles: dict[str, int] = field(default_factory=dict)
    failures: dict[str, int] = field(default_factory=dict)  # reason -> count

    @property
    def realtime_factor(self) -> float:
        """Seconds of audio made per wall-clock second by this run (0 when it made nothing)."""
        return self.produced_seconds / self.wall_seconds if self.wall_seconds > 0 and self.written else 0.0


# --------------------------------------------------------------------------------------------- the plan


def _variant(voice: Voice) -> str | None:
    return (voice.name.partition("+")[2] or None) if voice.engine == "espeak-ng" else None


def held_out_variants(voices: Sequence[Voice], seed: int, share: float = TEST_B_VARIANT_SHARE) -> frozenset[str]:
    """The espeak-ng variants whose every voice is held out as "test_b"; none when there are too few to spare."""
    variants = sorted({v for v in map(_variant, voices) if v})
    k = int(round(share * len(variants))) if len(variants) >= 10 else 0
    if k == 0:
        return frozenset()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7E57B]))
    return frozenset(variants[int(i)] for i in rng.choice(len(variants), size=k, replace=False))


def plan_item(
    index: int, sentence: Sentence, voices: Sequence[Voice], held_out: frozenset[str], seed: int, fps: float
) -> SynthItem:
    """Item ``index`` of the corpus: a pure function of its arguments."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index), 0x5117]))
    festival = [v for v in voices if v.engine == "festival"]
    espeak = [v for v in voices if v.engine != "festival"]
    pool = festival if festival and (not espeak or rng.random() < FESTIVAL_SHARE) else espeak
    voice = pool[int(rng.integers(len(pool)))]
    factor, offset = EMOTION_PROSODY.get(sentence.emotion, (1.0, 0))
    rate = int(np.clip(round(DEFAULT_RATE * factor * rng.uniform(*RATE_JITTER)), *RATE_LIMITS))
    pitch = int(np.clip(round(DEFAULT_PITCH + offset + rng.normal(0.0, PITCH_JITTER_SD)), *PITCH_LIMITS))
    draw = rng.random()
    if _variant(voice) in held_out:
        split = "test_b"
    elif draw < VAL_SHARE:
        split = "val"
    elif draw < VAL_SHARE + TEST_A_SHARE:
        split = "test_a"
    else:
        split = "train"
    return SynthItem(index, sentence, voice, rate, pitch, split, int(rng.integers(0, 2**63)), float(fps))


def _plan(seed: int, fps: float, voices: Sequence[Voice], expected: int) -> Iterator[SynthItem]:
    """Items 0, 1, 2, ... without end; the sentence list grows as needed (it is prefix-stable)."""
    held_out = held_out_variants(voices, seed)
    sentences = generate_sentences(max(16, expected), seed)
    index = 0
    while True:
        if index >= len(sentences):
            sentences = generate_sentences(2 * len(sentences), seed)
        yield plan_item(index, sentences[index], voices, held_out, seed, fps)
        index += 1


# --------------------------------------------------------------------------------------------- one item


@dataclass(frozen=True)
class _Context:
    out_dir: Path
    make_targets: TargetMaker | None


def with_noise_floor(audio: Audio, seed: int, level_dbfs: float = NOISE_FLOOR_DBFS) -> Audio:
    """The audio with a faint white noise floor (seeded). Engines write exact digital silence between words, which
    no microphone records and which throws the aligner's features off (whole sentences then fail to align)."""
    noise = np.random.default_rng(np.random.SeedSequence([int(seed), 0xF100])).standard_normal(len(audio.samples))
    return Audio((audio.samples + 10 ** (level_dbfs / 20) * noise).astype(np.float32), audio.sample_rate)


def _synth_one(item: SynthItem, ctx: _Context) -> dict:
    """Make one item's files and return its record (written last, so a crash leaves no half item)."""
    from ..alignment import align

    paths = item_paths(ctx.out_dir, item.id, shard_of(item.index))
    remove_item(paths)  # a stale record must not outlive the files it describes
    base = {"key": item.key, "id": item.id, "index": item.index}
    wav = paths.audio.with_suffix(".tts.wav")
    try:
        speak(item.sentence.spoken, item.voice, wav, item.rate, item.pitch)
        audio = with_noise_floor(decode_audio(wav, max_seconds=float("inf")), item.augment_seed)
    except SynthesisError as exc:
        record = {**base, "status": "failed", "reason": "synthesis", "message": exc.detail}
        write_json(paths.record, record)
        return record
    finally:
        wav.unlink(missing_ok=True)
    alignment = align(audio, item.sentence.spoken)
    if not alignment.ok or not alignment.words:
        record = {**base, "status": "failed", "reason": "alignment", "message": alignment.message}
        write_json(paths.record, record)
        return record
    make_targets = ctx.make_targets or default_target_maker()
    targets = make_targets(audio, alignment.words, alignment.phones, fps=item.fps, style=item.voice.style)
    targets = check_targets(targets, audio, item.fps, item.id)
    noisy, params = augment(audio.samples, audio.sample_rate, np.random.default_rng(item.augment_seed))
    write_flac(paths.audio, noisy)
    write_npy(paths.target, targets)
    row = {
        "id": item.id,
        "audio": paths.audio_rel,
        "text": item.sentence.text,
        "words": rounded_times(alignment.words),
        "phones": rounded_times(alignment.phones),
        "target": paths.target_rel,
        "subject": item.voice.style,
        "split": item.split,
        "fps": item.fps,
        "duration": round(audio.duration, 4),
        "spoken": item.sentence.spoken,
        "kind": item.sentence.kind,
        "emotion": item.sentence.emotion,
        "engine": item.voice.engine,
        "voice": item.voice.name,
        "accent": item.voice.accent,
        "gender": item.voice.gender,
        "rate": item.rate,
        "pitch": item.pitch,
        "augment": params,
        "unaligned": list(alignment.unaligned),
    }
    record = {**base, "status": "ok", "row": row}
    write_json(paths.record, record)
    return record


def _synth_block(block: list[SynthItem], ctx: _Context) -> list[dict]:
    return in_fresh_thread(lambda: [_synth_one(item, ctx) for item in block])


# --------------------------------------------------------------------------------------------- the run


def _remove_beyond(out_dir: Path, last_index: int) -> None:
    """Delete files of items past the corpus's end (made in flight, or by an earlier, larger run)."""
    for sub in ("audio", "targets", ITEM_DIR):
        folder = out_dir / sub
        if not folder.is_dir():
            continue
        for path in folder.rglob(f"{ID_PREFIX}*"):
            match = _ID_RE.match(path.name)
            if match and int(match.group(1)) > last_index:
                path.unlink(missing_ok=True)


def _write_outputs(out_dir: Path, rows: list[dict], fps: float, seed: int, hours: float) -> Path:
    from ..datasets.manifest import write_manifest

    manifest = write_manifest(out_dir, rows, dataset_info(fps, corpus="speechmesh-synth", seed=seed, hours=hours))
    engines = Counter(r["engine"] for r in rows)
    lines = [
        "# Synthetic speech corpus",
        "",
        f"{len(rows)} utterances, {sum(r['duration'] for r in rows) / 60:.1f} minutes, generated by speechmesh "
        f"(seed {seed}). Sentences are speechmesh's own; speech was synthesised with:",
        "",
    ]
    if engines.get("espeak-ng"):
        lines.append(
            f"- eSpeak NG (Debian package espeak-ng, GPL-3.0-or-later): {engines['espeak-ng']} utterances, "
            f"{sum(1 for r in {r['voice']: r for r in rows}.values() if r['engine'] == 'espeak-ng')} voices."
        )
    if engines.get("festival"):
        used = sorted({r["voice"] for r in rows if r["engine"] == "festival"})
        lines.append(
            f"- The Festival Speech Synthesis System (CSTR, University of Edinburgh; free licence) with the festvox "
            f"voices {', '.join(used)}: {engines['festival']} utterances."
        )
    lines += ["", "Targets are the speechmesh teacher rig's ARKit weights; timings from pocketsphinx forced alignment."]
    write_text(out_dir / "ATTRIBUTION.md", "\n".join(lines) + "\n")
    return manifest


def synth_corpus(
    hours: float,
    out_dir: Path,
    seed: int = 0,
    fps: float = 25.0,
    make_targets: TargetMaker | None = None,
    progress: bool = True,
    *,
    workers: int | None = None,
    voices: Sequence[Voice] | None = None,
) -> SynthSummary:
    """Make (or finish, or extend) the synthetic corpus of ``hours`` hours of audio in ``out_dir``.

    ``make_targets(audio, words, phones, fps=, style=)`` gives T × 52 weights (default: the teacher rig; with
    ``workers`` > 1 it must be a module-level function). ``voices`` defaults to every installed voice.
    ``workers`` defaults to min(2, CPUs). Returns counts, durations and the measured speed.
    """
    if not (isinstance(hours, (int, float)) and math.isfinite(hours) and hours > 0):
        raise ValueError(f"hours must be a positive number, got {hours!r}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    voices = list(voices) if voices is not None else available_voices()
    if not voices:
        raise SynthesisError(
            "no speech engine is installed; install the Debian packages espeak-ng, festival, festvox-kallpc16k, "
            "festvox-kdlpc16k and festvox-us-slt-hts."
        )
    target_s = float(hours) * 3600.0
    started = time.perf_counter()
    plan = _plan(seed, fps, voices, expected=int(target_s / 2.5) + 16)

    def ready(block: list[SynthItem]) -> list[dict] | None:
        records = [finished_record(item_paths(out_dir, item.id, shard_of(item.index)), item.key) for item in block]
        return None if any(r is None for r in records) else [{**r, "_resumed": True} for r in records]

    from tqdm import tqdm

    bar = tqdm(total=round(target_s), unit="s", desc="synth", disable=not progress, dynamic_ncols=True)
    rows: list[dict] = []
    failures: Counter[str] = Counter()
    total_s = produced_s = 0.0
    written = resumed = 0
    last_index = -1

    def ahead(pending: int) -> bool:
        # Start another block only while the blocks in flight may not already fill the corpus.
        per_block = total_s / max(1, last_index + 1) * BLOCK_SIZE if last_index >= 0 else EXPECTED_BLOCK_S
        return total_s + pending * per_block < target_s

    context = _Context(out_dir, make_targets)
    results = ordered_results(blocks(plan, BLOCK_SIZE), _synth_block, context, worker_count(workers), ready, ahead)
    try:
        for block, records in results:
            for record in records:
                if record["status"] != "ok":
                    failures[record["reason"]] += 1
                    continue
                row = record["row"]
                rows.append(row)
                total_s += row["duration"]
                if record.get("_resumed"):
                    resumed += 1
                else:
                    written += 1
                    produced_s += row["duration"]
                if total_s >= target_s:
                    break  # the rest of the block stays on disk, unlisted, so the block stays whole
            last_index = block[-1].index
            bar.update(min(round(total_s), round(target_s)) - bar.n)
            bar.set_postfix(new=written, kept=resumed, dropped=sum(failures.values()), refresh=False)
            if total_s >= target_s:
                break
            if (last_index + 1) % CHECKPOINT_EVERY < BLOCK_SIZE:
                _write_outputs(out_dir, rows, fps, seed, hours)
    finally:
        results.close()  # waits for items in flight, so that the clean-up below sees their files
        bar.close()
    _remove_beyond(out_dir, last_index)
    manifest = _write_outputs(out_dir, rows, fps, seed, hours)
    return SynthSummary(
        out_dir=out_dir,
        manifest=manifest,
        items=len(rows),
        audio_seconds=total_s,
        written=written,
        resumed=resumed,
        failed=sum(failures.values()),
        produced_seconds=produced_s,
        wall_seconds=time.perf_counter() - started,
        splits=dict(sorted(Counter(r["split"] for r in rows).items())),
        engines=dict(sorted(Counter(r["engine"] for r in rows).items())),
        styles=dict(sorted(Counter(r["subject"] for r in rows).items())),
        failures=dict(sorted(failures.items())),
    )
