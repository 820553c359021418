"""``speechmesh pseudo-label``: real English speech labelled by the teacher rig, in the manifest layout.

Synthetic voices alone generalise poorly to people, so real clips with transcripts (``manifest.tsv``: file,
transcript, transcript_source, speaker, gender, duration_s, license, source) are force-aligned to their transcripts
and labelled by the teacher rig. Words the aligner cannot place are skipped (listed in the row's ``unaligned``);
clips that cannot be read or aligned at all are dropped and counted by reason.

Splits: whole speakers are held out as "val_real" — by default every speaker of a LibriSpeech test-other clip with a
ground-truth transcript — and everything else is "train". Subjects (the teacher style the targets are made in) are
spread over the calm styles (``REAL_STYLES``: neutral, calm, soft, warm, as far as the teacher has them) by a
stable hash of the speaker, so the model sees real voices under several style codes, each speaker under one.
Each row keeps its clip's corpus, source, licence and transcript source; ``ATTRIBUTION.md`` in the output folder
sums them up with the corpora's citations, for the model card.

Audio is stored decoded (16 kHz mono FLAC, unaugmented) beside the targets, so the output folder stands alone.
Resuming works as for the synthetic corpus (see ``store``).
"""

from __future__ import annotations

import csv
import hashlib
import re
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..audio import decode_audio
from ..errors import DatasetError, SpeechmeshError
from .store import (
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
    worker_count,
    write_flac,
    write_json,
    write_npy,
    write_text,
)

TSV_NAME = "manifest.tsv"
TSV_COLUMNS = ("file", "transcript", "transcript_source", "speaker", "gender", "duration_s", "license", "source")
REAL_STYLES: tuple[str, ...] = ("neutral", "calm", "soft", "warm")
VAL_SPLIT, TRAIN_SPLIT = "val_real", "train"
BLOCK_SIZE = 8
MAX_CLIP_S = 600.0
ID_PREFIX = "real_"

# Citations the corpora ask for, by the corpus folder name; other folders are credited with their licence text.
CITATIONS: dict[str, str] = {
    "librispeech": (
        "V. Panayotov, G. Chen, D. Povey and S. Khudanpur, “Librispeech: an ASR corpus based on public domain audio "
        "books”, ICASSP 2015. LibriSpeech (c) 2014 Vassil Panayotov, CC BY 4.0; audio from LibriVox (public domain)."
    ),
    "vctk": (
        "C. Veaux, J. Yamagishi and K. MacDonald, “CSTR VCTK Corpus: English Multi-speaker Corpus for CSTR Voice "
        "Cloning Toolkit”, The Centre for Speech Technology Research (CSTR), University of Edinburgh. CC BY 4.0."
    ),
    "ljspeech": "K. Ito and L. Johnson, “The LJ Speech Dataset”, 2017. Public domain; audio recorded by LibriVox.",
}


@dataclass(frozen=True)
class RealClip:
    """One clip of the real corpus and everything that determines its item."""

    index: int
    file: str  # relative to the corpus folder
    transcript: str
    transcript_source: str
    speaker: str
    gender: str
    license: str
    source: str
    corpus: str  # the first folder of ``file`` ("librispeech", "vctk", ...)
    split: str
    style: str
    fps: float

    @property
    def id(self) -> str:
        stem = self.file.rsplit(".", 1)[0]
        return ID_PREFIX + re.sub(r"[^A-Za-z0-9_.-]+", "_", stem)

    @property
    def key(self) -> str:
        # The index is left out: clips added to or removed from the TSV do not invalidate the others.
        return item_key({k: v for k, v in asdict(self).items() if k != "index"})


@dataclass
class RealSummary:
    """What a pseudo-labelling run left in ``out_dir`` and what it cost."""

    out_dir: Path
    manifest: Path
    clips: int  # rows in the manifest
    audio_seconds: float
    written: int  # clips labelled by this run
    resumed: int  # clips found finished on disk and kept
    dropped: int  # clips that could not be read or aligned
    produced_seconds: float
    wall_seconds: float
    dropped_by_reason: dict[str, int] = field(default_factory=dict)
    splits: dict[str, int] = field(default_factory=dict)
    speakers: dict[str, int] = field(default_factory=dict)  # split -> number of speakers
    corpora: dict[str, int] = field(default_factory=dict)
    unaligned_words: int = 0  # transcript words skipped by the aligner over all kept clips

    @property
    def realtime_factor(self) -> float:
        return self.produced_seconds / self.wall_seconds if self.wall_seconds > 0 and self.written else 0.0


# --------------------------------------------------------------------------------------------- reading


def read_corpus_tsv(corpus_dir: Path) -> list[dict[str, str]]:
    """The rows of ``corpus_dir/manifest.tsv`` (tab-separated, with a header naming ``TSV_COLUMNS``)."""
    path = Path(corpus_dir) / TSV_NAME
    if not path.is_file():
        raise DatasetError(f"{path} does not exist; point --corpus at a folder with a {TSV_NAME}.")
    try:
        with path.open(encoding="utf-8", newline="") as f:
            reader = csv.DictReader(f, delimiter="\t")
            missing = [c for c in TSV_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise DatasetError(
                    f"{path} lacks the column(s) {', '.join(missing)}; its header must name {', '.join(TSV_COLUMNS)}."
                )
            rows = [{k: (v or "").strip() for k, v in row.items() if k} for row in reader]
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path} is not UTF-8 text ({exc}).") from None
    for lineno, row in enumerate(rows, 2):
        if not row["file"] or not row["speaker"]:
            raise DatasetError(f"{path} line {lineno} has an empty file or speaker.")
    return rows


def is_test_other_ground_truth(row: dict[str, str]) -> bool:
    """The default held-out rule: a LibriSpeech test-other clip with its ground-truth transcript."""
    return "test-other" in row.get("source", "") and row.get("transcript_source") == "ground_truth"


def speaker_style(speaker: str, styles: Sequence[str]) -> str:
    """The calm teacher style a real speaker's clips are labelled in (stable hash over ``REAL_STYLES``)."""
    calm = [s for s in REAL_STYLES if s in styles] or sorted(styles)[:1]
    if not calm:
        raise ValueError("there are no teacher styles to label real speech with")
    digest = hashlib.sha256(speaker.encode("utf-8")).digest()
    return calm[int.from_bytes(digest[:8], "big") % len(calm)]


def plan_clips(
    rows: Sequence[dict[str, str]],
    fps: float,
    styles: Sequence[str],
    heldout: Callable[[dict[str, str]], bool] | None = None,
    style_for_speaker: Callable[[str], str] | None = None,
) -> list[RealClip]:
    """One RealClip per row, in file order; every clip of a speaker with a held-out clip goes to "val_real"."""
    rule = heldout or is_test_other_ground_truth
    held_speakers = {row["speaker"] for row in rows if rule(row)}
    choose = style_for_speaker or (lambda speaker: speaker_style(speaker, styles))
    clips = []
    for index, row in enumerate(sorted(rows, key=lambda r: r["file"])):
        clips.append(
            RealClip(
                index=index,
                file=row["file"],
                transcript=row["transcript"],
                transcript_source=row["transcript_source"],
                speaker=row["speaker"],
                gender=row["gender"],
                license=row["license"],
                source=row["source"],
                corpus=Path(row["file"]).parts[0] if len(Path(row["file"]).parts) > 1 else "",
                split=VAL_SPLIT if row["speaker"] in held_speakers else TRAIN_SPLIT,
                style=choose(row["speaker"]),
                fps=float(fps),
            )
        )
    return clips


# --------------------------------------------------------------------------------------------- one clip


@dataclass(frozen=True)
class _Context:
    corpus_dir: Path
    out_dir: Path
    make_targets: TargetMaker | None


def _label_one(clip: RealClip, ctx: _Context) -> dict:
    from ..alignment import align

    paths = item_paths(ctx.out_dir, clip.id, clip.corpus or "other")
    remove_item(paths)
    base = {"key": clip.key, "id": clip.id, "index": clip.index, "file": clip.file}

    def failed(reason: str, message: str) -> dict:
        record = {**base, "status": "failed", "reason": reason, "message": message}
        write_json(paths.record, record)
        return record

    try:
        audio = decode_audio(ctx.corpus_dir / clip.file, max_seconds=MAX_CLIP_S)
    except SpeechmeshError as exc:
        return failed("audio", exc.detail)
    if not clip.transcript.strip():
        return failed("transcript", "the clip has no transcript")
    try:
        alignment = align(audio, clip.transcript)
    except SpeechmeshError as exc:
        return failed("transcript", exc.detail)
    if not alignment.ok or not alignment.words:
        return failed("alignment", alignment.message or "no word could be aligned")
    make_targets = ctx.make_targets or default_target_maker()
    targets = make_targets(audio, alignment.words, alignment.phones, fps=clip.fps, style=clip.style)
    targets = check_targets(targets, audio, clip.fps, clip.file)
    write_flac(paths.audio, audio.samples)
    write_npy(paths.target, targets)
    row = {
        "id": clip.id,
        "audio": paths.audio_rel,
        "text": clip.transcript,
        "words": rounded_times(alignment.words),
        "phones": rounded_times(alignment.phones),
        "target": paths.target_rel,
        "subject": clip.style,
        "split": clip.split,
        "fps": clip.fps,
        "duration": round(audio.duration, 4),
        "speaker": clip.speaker,
        "gender": clip.gender,
        "corpus": clip.corpus,
        "file": clip.file,
        "transcript_source": clip.transcript_source,
        "license": clip.license,
        "source": clip.source,
        "unaligned": list(alignment.unaligned),
    }
    record = {**base, "status": "ok", "row": row}
    write_json(paths.record, record)
    return record


def _label_block(block: list[RealClip], ctx: _Context) -> list[dict]:
    return in_fresh_thread(lambda: [_label_one(clip, ctx) for clip in block])


# --------------------------------------------------------------------------------------------- attribution


def attribution_markdown(rows: Sequence[dict], dropped: int = 0) -> str:
    """A summary of where the kept clips come from, their licences and the citations their corpora ask for."""
    by_corpus: dict[str, list[dict]] = defaultdict(list)
    for row in rows:
        by_corpus[row.get("corpus") or "other"].append(row)
    lines = [
        "# Real speech, pseudo-labelled",
        "",
        f"{len(rows)} clips, {sum(r['duration'] for r in rows) / 60:.1f} minutes, "
        f"{len({r['speaker'] for r in rows})} speakers"
        + (f" ({dropped} clips dropped: unreadable or not alignable)" if dropped else "")
        + ". Targets are the speechmesh teacher rig's ARKit weights from forced alignment of the transcripts; "
        "machine-made transcripts (transcript_source other than ground_truth) may contain wrong words.",
        "",
        "| corpus | clips | minutes | speakers | ground-truth transcripts | licence |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for corpus in sorted(by_corpus):
        group = by_corpus[corpus]
        licences = "; ".join(sorted({r["license"] for r in group if r.get("license")})) or "unknown"
        truth = sum(r.get("transcript_source") == "ground_truth" for r in group)
        lines.append(
            f"| {corpus} | {len(group)} | {sum(r['duration'] for r in group) / 60:.1f} | "
            f"{len({r['speaker'] for r in group})} | {truth} | {licences.replace('|', '/')} |"
        )
    lines += ["", "## Citations", ""]
    for corpus in sorted(by_corpus):
        lines.append(f"- {corpus}: {CITATIONS.get(corpus, 'see the licence above; credit the original authors.')}")
    lines += ["", "Each row of manifest.jsonl keeps its clip's corpus, source, license and transcript_source."]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------- the run


def pseudo_label_real(
    corpus_dir: Path,
    out_dir: Path,
    fps: float = 25.0,
    make_targets: TargetMaker | None = None,
    heldout: Callable[[dict[str, str]], bool] | None = None,
    progress: bool = True,
    *,
    workers: int | None = None,
    files: Iterable[str] | None = None,
    style_for_speaker: Callable[[str], str] | None = None,
) -> RealSummary:
    """Align and teacher-label the clips of ``corpus_dir/manifest.tsv`` into a manifest dataset in ``out_dir``.

    ``heldout(row)`` marks clips whose speakers go, with all their clips, to "val_real" (default: LibriSpeech
    test-other clips with ground-truth transcripts). ``files`` limits the run to those clips (paths as in the TSV;
    splits are still decided over the whole TSV). ``style_for_speaker`` overrides the speaker -> style mapping.
    """
    started = time.perf_counter()
    corpus_dir, out_dir = Path(corpus_dir), Path(out_dir)
    if corpus_dir.resolve() == out_dir.resolve():
        raise DatasetError("the output folder must not be the corpus folder; choose another --out.")
    rows = read_corpus_tsv(corpus_dir)
    from ..teacher.styles import TEACHER_STYLES

    clips = plan_clips(rows, fps, sorted(TEACHER_STYLES), heldout, style_for_speaker)
    if files is not None:
        wanted = set(files)
        unknown = sorted(wanted - {c.file for c in clips})
        if unknown:
            raise DatasetError(
                f"{corpus_dir / TSV_NAME} lists no clip {unknown[0]!r}; use paths as in its file column."
            )
        clips = [c for c in clips if c.file in wanted]
    out_dir.mkdir(parents=True, exist_ok=True)

    def ready(block: list[RealClip]) -> list[dict] | None:
        records = [finished_record(item_paths(out_dir, c.id, c.corpus or "other"), c.key) for c in block]
        return None if any(r is None for r in records) else [{**r, "_resumed": True} for r in records]

    from tqdm import tqdm

    total = sum(float(r["duration_s"] or 0) for r in rows if files is None or r["file"] in set(files or ()))
    bar = tqdm(total=round(total), unit="s", desc="pseudo-label", disable=not progress, dynamic_ncols=True)
    kept: list[dict] = []
    dropped: Counter[str] = Counter()
    written = resumed = 0
    produced = 0.0
    context = _Context(corpus_dir, out_dir, make_targets)
    results = ordered_results(blocks(clips, BLOCK_SIZE), _label_block, context, worker_count(workers), ready)
    try:
        for _block, records in results:
            for record in records:
                if record["status"] != "ok":
                    dropped[record["reason"]] += 1
                    continue
                kept.append(record["row"])
                if record.get("_resumed"):
                    resumed += 1
                else:
                    written += 1
                    produced += record["row"]["duration"]
            bar.update(min(round(sum(r["duration"] for r in kept)), bar.total) - bar.n)
            bar.set_postfix(new=written, kept=resumed, dropped=sum(dropped.values()), refresh=False)
    finally:
        results.close()
        bar.close()

    from ..datasets.manifest import write_manifest

    info = dataset_info(fps, corpus="speechmesh-real-pseudo-labelled", source=corpus_dir.name)
    manifest = write_manifest(out_dir, kept, info)
    write_text(out_dir / "ATTRIBUTION.md", attribution_markdown(kept, sum(dropped.values())))
    speakers: dict[str, set[str]] = defaultdict(set)
    for row in kept:
        speakers[row["split"]].add(row["speaker"])
    return RealSummary(
        out_dir=out_dir,
        manifest=manifest,
        clips=len(kept),
        audio_seconds=sum(r["duration"] for r in kept),
        written=written,
        resumed=resumed,
        dropped=sum(dropped.values()),
        produced_seconds=produced,
        wall_seconds=time.perf_counter() - started,
        dropped_by_reason=dict(sorted(dropped.items())),
        splits=dict(sorted(Counter(r["split"] for r in kept).items())),
        speakers={k: len(v) for k, v in sorted(speakers.items())},
        corpora=dict(sorted(Counter(r["corpus"] for r in kept).items())),
        unaligned_words=sum(len(r["unaligned"]) for r in kept),
    )
