"""``speechmesh import-video``: talking-face videos → a manifest dataset of real face motion.

For each clip: the audio track is written as 16 kHz WAV, every frame is tracked (``tracks/ID.npz``, the
tracker's raw output at the video's own frame times, head pose included), and, once all clips of the subject
are tracked, the subject's rest face is found, the face motion is turned into ARKit weights on the template
(``targets/ID.npy`` at the model's frame rate, NaN rows where the face was lost) and the tracked lip opening is
kept beside it (``opening/ID.npy``) for ``benchmarks/human_motion.py``.

Resumable: a clip whose track and audio are already in ``--out`` is not decoded or tracked again, so an
interrupted import picks up where it stopped. A clip that cannot be imported (no audio, not a video,
truncated) is refused with its reason in the summary; the rest of the batch goes on.

Splits: clips sorted by name; every ``split_every``-th clip, starting with the first, is ``test`` (held out
from training and model selection), the one half-way between two test clips is ``val``, the rest ``train``.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..datasets.manifest import write_manifest
from ..errors import SpeechmeshError, VideoError
from ..face.arkit import ARKIT_BLENDSHAPES
from ..face.template import Template
from ..lipsync_metrics import inside_words
from ..words import Word, words_to_json
from . import geometry, targets
from .decode import VIDEO_SUFFIXES, iter_frames, probe, read_audio
from .tracker import BUNDLED_MODEL_SHA256, TRACKER_NAME, FaceTracker, Track, resolve_model, sha256_of

AUDIO_RATE = 16000
GRID_UNITS_PER_SECOND = 25000.0  # GRID .align files count 1/1000 of a 25 fps video frame
SILENCE_TOKENS = frozenset({"sil", "sp", "<sil>", "sil>"})
REST_SHARE = 0.1  # a subject's rest face: their frames in the smallest tenth of lip openings


@dataclass
class ImportSettings:
    out: Path
    subject: str
    fps: float = 25.0  # the model's frame rate; targets are resampled to it
    template: str = "default"  # "default" or an ARKit-named .glb avatar
    method: str = targets.DEFAULT_TARGET_METHOD
    transcripts: Path | None = None  # lines "CLIP_STEM transcript…", or a JSON object {stem: transcript}
    align_dir: Path | None = None  # GRID-style STEM.align files (start end word, 1/25000 s)
    recognise: bool = False  # no transcript: recognise the speech (Whisper tiny.en) at import time
    split_every: int = 10
    tracker_model: Path | None = None


@dataclass
class ImportSummary:
    clips: int = 0
    seconds: float = 0.0
    frames_tracked: int = 0
    frames_lost: int = 0
    refused: dict[str, str] = field(default_factory=dict)  # file → why
    manifest: str = ""

    def to_dict(self) -> dict:
        return {"clips": self.clips, "seconds": round(self.seconds, 2), "frames_tracked": self.frames_tracked,
                "frames_lost": self.frames_lost, "clips_refused": len(self.refused), "refused": self.refused,
                "manifest": self.manifest}  # fmt: skip


def find_videos(inputs: Sequence[str | Path]) -> list[Path]:
    """Video files named directly, or found (recursively, by suffix) in folders; sorted, without repeats."""
    found: dict[Path, None] = {}
    for item in inputs:
        p = Path(item).expanduser()
        if p.is_dir():
            for f in sorted(p.rglob("*")):
                if f.is_file() and f.suffix.lower() in VIDEO_SUFFIXES:
                    found[f] = None
        else:
            found[p] = None  # a missing or odd file is refused later with its reason
    return sorted(found, key=lambda f: (f.stem, str(f)))


def split_of(index: int, every: int) -> str:
    if every <= 1:
        return "train"
    k = index % every
    return "test" if k == 0 else "val" if every >= 4 and k == every // 2 else "train"


def read_grid_align(path: Path) -> list[Word]:
    """Words of a GRID .align file (``start end word`` in 1/25000 s), silences dropped."""
    words = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 3:
            raise VideoError(f"{path} line {lineno}: expected 'start end word', got {line!r}.")
        try:
            start, end = float(parts[0]) / GRID_UNITS_PER_SECOND, float(parts[1]) / GRID_UNITS_PER_SECOND
        except ValueError:
            raise VideoError(f"{path} line {lineno}: start and end must be numbers, got {line!r}.") from None
        if parts[2].lower() not in SILENCE_TOKENS and end > start:
            words.append(Word(parts[2].lower(), start, end))
    return words


def read_transcripts(path: Path) -> dict[str, str]:
    """``{clip stem: transcript}`` from a JSON object or from lines ``STEM transcript…``."""
    text = path.read_text(encoding="utf-8")
    if path.suffix.lower() == ".json":
        data = json.loads(text)
        if not isinstance(data, dict):
            raise VideoError(f"{path}: a JSON transcripts file must map clip names to transcripts.")
        return {str(k): str(v) for k, v in data.items()}
    out = {}
    for line in text.splitlines():
        parts = line.strip().split(maxsplit=1)
        if len(parts) == 2:
            out[Path(parts[0]).stem] = parts[1]
    return out


def load_template(ref: str) -> Template:
    if ref == "default":
        from ..face.default import default_template

        return default_template()
    from ..face.avatars import load_gltf

    return load_gltf(ref)


def check_complete(video: Path, what: str, decoded: float, declared: float, share: float = 0.9) -> None:
    """A file cut short decodes without complaint up to where its data ends; its header still says how long it
    was. Less than ``share`` of that is a truncated file, not a short clip."""
    if declared > 0 and decoded < share * declared:
        raise VideoError(
            f"{video}: truncated or damaged: its header says {declared:.2f} s but only {decoded:.2f} s of {what} "
            "could be decoded; copy the file again or re-export it."
        )


def track_clip(video: Path, audio_out: Path, track_out: Path, model: Path, on_frame: Callable[[], None]) -> Track:
    """Write the audio and track every frame, each unless its file exists; both are written atomically, so
    they are the resume points of an interrupted import."""
    import soundfile as sf

    info = probe(video)
    if not info.has_audio:
        raise VideoError(f"{video}: has no audio stream; import-video learns motion from speech, so it needs sound.")
    if not audio_out.is_file():
        samples = read_audio(video, AUDIO_RATE)
        check_complete(video, "audio", len(samples) / AUDIO_RATE, info.duration)
        tmp = audio_out.with_name(f".{audio_out.name}.tmp.wav")
        sf.write(tmp, samples, AUDIO_RATE, subtype="PCM_16", format="WAV")
        tmp.replace(audio_out)
    if track_out.is_file():
        return Track.load(track_out)
    with FaceTracker(model) as tracker:
        track = tracker.track(iter_frames(video), info.fps, on_frame=on_frame)
    if not track.valid.any():
        raise VideoError(f"{video}: no face was found in any of its {track.n_frames} frames.")
    check_complete(video, "video", float(track.times[-1]) + 1.0 / (info.fps or 25.0), info.duration)
    track.save(track_out)
    return track


@dataclass
class SubjectMatch:
    """A subject's rest face matched to a template, from all their tracked clips."""

    rest: np.ndarray  # 478 × 3, pose-free (``geometry.rest_face``)
    correspondence: targets.Correspondence
    rest_cut: float  # lip openings at most this are rest frames (the smallest ``share``)
    aligned: list[np.ndarray]  # each track's pose-free landmarks, in the order given


def match_subject(tracks: Sequence[Track], template: Template, share: float = REST_SHARE) -> SubjectMatch:
    """The rest face (frames in the smallest ``share`` of lip openings) and its correspondence to ``template``."""
    aligned = [geometry.remove_head_pose(t.landmarks, t.valid) for t in tracks]
    opening = np.concatenate([geometry.lip_opening(t.landmarks) for t in tracks])
    rest = geometry.rest_face(np.concatenate(aligned), opening, share)
    return SubjectMatch(
        rest, targets.build_correspondence(rest, template), float(np.nanquantile(opening, share)), aligned
    )


def clip_targets(
    track: Track, rest: np.ndarray, template: Template, corr: targets.Correspondence, method: str, n_out: int,
    fps: float, rest_cut: float, aligned: np.ndarray | None = None, words: Sequence[Word] | None = None,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(targets n_out × K in the template's order, tracked opening n_out), NaN where the face was lost;
    ``aligned``: the track's pose-free landmarks when already computed; ``words``: the clip's timed words, which
    tell speaking frames for ``targets.close_at_contact``."""
    if aligned is None:
        aligned = geometry.remove_head_pose(track.landmarks, track.valid)
    opening = geometry.lip_opening(track.landmarks)
    if method == "landmarks":
        weights = targets.landmark_solve(aligned, rest, template, corr)
    else:
        weights = targets.blendshape_targets(
            track.blendshapes, track.blendshape_names, opening, template, corr.scale, opening <= rest_cut
        )
    video_fps = track.fps or fps
    speaking = inside_words(words, track.times + 0.5 / video_fps) if words else None
    weights = targets.close_at_contact(weights, opening, rest_cut, template, template.basis_names, speaking)
    valid = track.valid & np.isfinite(weights).all(axis=1)
    both = np.concatenate([weights, opening[:, None]], axis=1)
    out, ok = geometry.resample_to_frames(track.times, both, valid, video_fps, fps, n_out)
    out[~ok] = np.nan
    return out[:, :-1].astype(np.float32), out[:, -1].astype(np.float32)


def import_videos(
    inputs: Sequence[str | Path], settings: ImportSettings, log: Callable[[str], None] = print
) -> ImportSummary:
    """Import every video (see the module doc); returns the summary, also written as import_summary.json."""
    from tqdm import tqdm

    if settings.method not in targets.TARGET_METHODS:
        raise SpeechmeshError(f"target method {settings.method!r} is unknown; use one of {targets.TARGET_METHODS}.")
    out = settings.out
    for sub in ("audio", "tracks", "targets", "opening"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    template = load_template(settings.template)
    model = resolve_model(settings.tracker_model, BUNDLED_MODEL_SHA256 if settings.tracker_model is None else None)
    transcripts = read_transcripts(settings.transcripts) if settings.transcripts else {}
    videos = find_videos(inputs)
    summary = ImportSummary()

    # 1. audio and tracks (the slow part; skipped for clips already done)
    todo, estimated = [], 0
    for v in videos:
        cid = f"{settings.subject}_{v.stem}"
        done = (out / "tracks" / f"{cid}.npz").is_file() and (out / "audio" / f"{cid}.wav").is_file()
        if not (out / "tracks" / f"{cid}.npz").is_file():
            try:
                info = probe(v)
                estimated += max(1, round(info.duration * (info.fps or 25)))
            except VideoError:
                pass  # refused below, with the reason
        todo.append((v, cid, done))
    tracks: dict[str, tuple[Path, Track]] = {}
    with tqdm(total=estimated, desc="tracking", unit="frame", file=sys.stderr, disable=estimated == 0) as bar:
        for v, cid, done in todo:
            try:
                if done:
                    track = Track.load(out / "tracks" / f"{cid}.npz")
                else:
                    track = track_clip(v, out / "audio" / f"{cid}.wav", out / "tracks" / f"{cid}.npz", model,
                                       on_frame=lambda: bar.update(1))  # fmt: skip
                tracks[cid] = (v, track)
            except (VideoError, OSError) as exc:
                summary.refused[str(v)] = getattr(exc, "detail", None) or str(exc)
                log(f"refused: {summary.refused[str(v)]}")
    if not tracks:
        raise VideoError(f"none of the {len(videos)} video(s) could be imported: {summary.refused}")

    # 2. the subject's rest face and its match to the template, from every tracked clip
    match = match_subject([t for _, t in tracks.values()], template)
    aligned_by_clip = dict(zip(tracks, match.aligned, strict=True))

    # 3. targets at the model's frame rate, and the manifest
    import soundfile as sf

    lines = []
    for index, (cid, (video, track)) in enumerate(sorted(tracks.items())):
        audio_path = out / "audio" / f"{cid}.wav"
        n_out = max(1, round(sf.info(str(audio_path)).duration * settings.fps))
        words = None
        if settings.align_dir and (settings.align_dir / f"{video.stem}.align").is_file():
            words = read_grid_align(settings.align_dir / f"{video.stem}.align")
        weights, opening = clip_targets(track, match.rest, template, match.correspondence, settings.method, n_out,
                                        settings.fps, match.rest_cut, aligned_by_clip[cid], words)  # fmt: skip
        if settings.template == "default":
            weights = targets.to_arkit(weights, template.basis_names)
        np.save(out / "targets" / f"{cid}.npy", weights)
        np.save(out / "opening" / f"{cid}.npy", opening)
        line: dict = {"id": cid, "audio": f"audio/{cid}.wav", "target": f"targets/{cid}.npy",
                      "subject": settings.subject, "split": split_of(index, settings.split_every),
                      "fps": settings.fps}  # fmt: skip
        if words:
            line["words"] = words_to_json(words)
            line["text"] = " ".join(w.word for w in words)
        elif video.stem in transcripts:
            line["text"] = transcripts[video.stem]
        elif settings.recognise:
            from ..audio import decode_audio
            from ..transcribe import transcribe

            line["text"] = transcribe(decode_audio(audio_path)).text
        lost = int(np.isnan(weights).all(axis=1).sum())
        line.update(track=f"tracks/{cid}.npz", opening=f"opening/{cid}.npy", frames_lost=lost, source=str(video))
        lines.append(line)
        summary.clips += 1
        summary.seconds += n_out / settings.fps
        summary.frames_tracked += int(track.valid.sum())
        summary.frames_lost += int((~track.valid).sum())

    info = {
        "output_space": "weights", "fps": settings.fps,
        "template": "default" if settings.template == "default" else str(Path(settings.template).resolve()),
        "basis_names": list(ARKIT_BLENDSHAPES) if settings.template == "default" else list(template.basis_names),
        "target_method": settings.method, "tracker": TRACKER_NAME, "tracker_model_sha256": sha256_of(model),
        "rest_face_share": REST_SHARE, "split_every": settings.split_every,
    }  # fmt: skip
    manifest = write_manifest(out, lines, info)
    summary.manifest = str(manifest)
    (out / "import_summary.json").write_text(json.dumps(summary.to_dict(), indent=2) + "\n")
    return summary
