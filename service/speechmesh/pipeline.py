"""The one pipeline that the CLI, REST and gRPC all call: request → features → backend → Animation.

It comes in three stages so that a batching pool can run the CPU-heavy front end of many requests in
parallel, the model on a batch of them at once, and the cheap finishing step per request:

    prepared = pipeline.prepare(request)          # decode, mel, alignment or recognition, word vectors
    outputs = pipeline.infer([prepared, ...])     # one padded batch through the network (model backend)
    result = pipeline.finish(prepared, output)    # clip, blinks, the Animation on its template

``pipeline.run(request)`` does all three for one request.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from functools import cached_property
from pathlib import Path
from typing import Literal

import numpy as np

from .animation import Animation
from .audio import DEFAULT_MAX_SECONDS, Audio, decode_audio
from .emotion import AUTO, EmotionSource, EmotionSpec, EmotionTrack, check_strength, parse_emotion
from .errors import ModelDirError, SpeechmeshError, UnknownStyleError
from .face.template import Template
from .features import ClipFeatures, extract_features
from .styles import StyleSpec, style_vector
from .text import validate_transcript
from .words import Phone, Word, parse_words, words_to_json

Backend = Literal["model", "procedural"]
BACKENDS: tuple[str, ...] = ("model", "procedural")
DEFAULT_MODEL_DIR = Path(__file__).resolve().parent / "models" / "default"


class UnknownBackendError(SpeechmeshError):
    kind = "unknown-backend"


@dataclass
class AnimateRequest:
    """What a caller sends: audio, and a transcript or word timestamps (or neither)."""

    audio: bytes | Audio
    text: str | None = None
    words: str | Sequence[dict] | Sequence[Word] | None = None  # JSON text, dicts, or Words
    style: StyleSpec = None
    backend: Backend = "model"
    transcribe: bool = True  # recognise speech when there is no transcript; False: audio-only
    blinks: bool = False  # add seeded, natural blinks (not predicted from speech)
    seed: int = 0
    emotion: EmotionSpec = AUTO  # "auto" (read from the voice and words), "neutral", a name, a mix or time codes
    emotion_strength: float = 1.0  # 0–1, scales every emotion weight


@dataclass
class Prepared:
    request: AnimateRequest
    audio: Audio
    features: ClipFeatures
    style: np.ndarray | str | None  # model: style vector; procedural: teacher style (name or mix)
    timings: dict[str, float] = field(default_factory=dict)
    emotion: Emotion | None = None  # None only for Prepared made before emotions existed (tests)


@dataclass(frozen=True)
class Emotion:
    """A request's emotion: the track (before strength), where it came from and its frames (T × 10, scaled)."""

    track: EmotionTrack
    source: EmotionSource
    strength: float
    frames: np.ndarray

    def metadata(self, applied_by: str | None) -> dict:
        """What the response reports, in the form a caller can send back as ``emotion``."""
        return {"source": self.source, "strength": self.strength, "track": self.track.to_json(),
                "applied_by": applied_by}  # fmt: skip


@dataclass
class Frames:
    """Finished frames: weights (T × K) or offsets (T × V × 3), and how many bilabials the constraint closed."""

    weights: np.ndarray | None
    offsets: np.ndarray | None
    bilabials_closed: int = 0


@dataclass
class PipelineSettings:
    model_dir: Path | None = None  # None: the bundled default model
    engine: Literal["onnx", "torch", "card"] = "onnx"  # card: read the model card only (see inference.Predictor)
    threads: int = 1
    onnx_providers: tuple[str, ...] = ("CPUExecutionProvider",)  # ONNX Runtime execution providers, preferred first
    fps: float = 25.0  # frame rate of the procedural backend when no model is loaded
    max_audio_seconds: float = DEFAULT_MAX_SECONDS
    default_backend: Backend = "model"
    # Shut the network's lips over the aligned P/B/M phones (teacher/constraints.py); False: the raw network.
    close_bilabials: bool = True


class Pipeline:
    """Holds the loaded model (if any) and the face template; safe to share between threads."""

    def __init__(self, settings: PipelineSettings | None = None) -> None:
        self.settings = settings or PipelineSettings()
        self._lock = threading.Lock()

    # --- what is loaded ------------------------------------------------------------------------------------

    @cached_property
    def predictor(self):
        from .inference import Predictor

        model_dir = self.settings.model_dir or DEFAULT_MODEL_DIR
        if not (Path(model_dir) / "model.json").is_file():
            raise ModelDirError(
                f"no model in {model_dir}; train one with `speechmesh train` or use backend 'procedural'."
            )
        return Predictor(model_dir, engine=self.settings.engine, threads=self.settings.threads,
                         providers=self.settings.onnx_providers)  # fmt: skip

    @property
    def has_model(self) -> bool:
        try:
            self.predictor  # noqa: B018 - loads on first use
        except ModelDirError:
            return False
        return True

    @cached_property
    def template(self) -> Template:
        from .face.default import default_template

        return default_template()

    @property
    def fps(self) -> float:
        return self.predictor.card.fps if self.has_model else self.settings.fps

    def styles(self, backend: Backend = "model") -> list[str]:
        if backend == "model":
            return list(self.predictor.card.styles)
        from .teacher.styles import TEACHER_STYLES

        return list(TEACHER_STYLES)

    # --- the three stages ----------------------------------------------------------------------------------

    def prepare(self, request: AnimateRequest) -> Prepared:
        """Validate the request and compute its features (CPU-heavy; run in parallel across requests)."""
        backend = request.backend or self.settings.default_backend
        if backend not in BACKENDS:
            raise UnknownBackendError(f"unknown backend {backend!r}; choose one of: {', '.join(BACKENDS)}.")
        t0 = time.perf_counter()
        audio = (
            request.audio
            if isinstance(request.audio, Audio)
            else decode_audio(request.audio, max_seconds=self.settings.max_audio_seconds)
        )
        decode_s = time.perf_counter() - t0
        text = validate_transcript(request.text) if request.text else None
        words = self._words(request.words, audio.duration)
        if backend == "model":
            card = self.predictor.card
            style = style_vector(card.styles, request.style)
            fps, text_model = card.fps, card.text_model
        else:
            style = self._teacher_style(request.style)
            fps, text_model = self.fps, None
        features = extract_features(
            audio,
            fps=fps,
            text=text,
            words=words,
            text_model=text_model,
            transcribe_missing=request.transcribe,
            word_vectors=backend == "model",
            phone_features=backend == "model" and self.predictor.card.config.phone_dim > 0,
        )
        t0 = time.perf_counter()
        emotion = self.emotion_of(request, audio, features, fps)
        timings = {"decode": decode_s, **features.timings, "emotion": time.perf_counter() - t0}
        request = replace(request, backend=backend)
        return Prepared(request, audio, features, style, timings, emotion)

    def infer(self, batch: Sequence[Prepared]) -> list[np.ndarray]:
        """Backend outputs (T × D) for prepared requests; model requests run as one padded batch."""
        outputs: list[np.ndarray | None] = [None] * len(batch)
        model_idx = [i for i, p in enumerate(batch) if p.request.backend == "model"]
        if model_idx:
            t0 = time.perf_counter()
            takes = self.predictor.n_emotions > 0  # else the rig's expression is added in finish_frames
            results = self.predictor.predict_many(
                [(batch[i].features, batch[i].style, _frames(batch[i]) if takes else None) for i in model_idx]
            )
            seconds = time.perf_counter() - t0
            for i, out in zip(model_idx, results, strict=True):
                outputs[i] = out
                batch[i].timings["model"] = seconds
                batch[i].timings["batch_size"] = len(model_idx)
        for i, p in enumerate(batch):
            if p.request.backend == "procedural":
                from .teacher.rig import teacher_weights

                t0 = time.perf_counter()
                outputs[i] = teacher_weights(p.audio, p.features.words, p.features.phones, self.fps, p.style,
                                             emotion=_frames(p))  # fmt: skip
                p.timings["procedural"] = time.perf_counter() - t0
        return outputs  # type: ignore[return-value]

    def finish(self, prepared: Prepared, output: np.ndarray) -> Animation:
        features = prepared.features
        request = prepared.request
        if request.backend == "model":
            card = self.predictor.card
            model_id, fps, space, names = card.id, card.fps, card.output_space, list(card.basis_names)
        else:
            from .face.arkit import ARKIT_BLENDSHAPES

            model_id, fps, space, names = "procedural", self.fps, "weights", list(ARKIT_BLENDSHAPES)
        drawn_by = self.emotion_drawn_by(request.backend)
        rig_emotion = request.backend == "model" and drawn_by == "rig"
        frames = self.finish_frames(output, backend=request.backend, space=space, names=names, phones=features.phones,
                                    duration=prepared.audio.duration, fps=fps, blinks=request.blinks,
                                    seed=request.seed, emotion=_frames(prepared) if rig_emotion else None)  # fmt: skip
        weights, offsets = frames.weights, frames.offsets
        metadata = {
            "backend": request.backend,
            "transcript": features.transcript,
            "word_source": features.word_source,
            "text_used": features.text_present,
            "unaligned_words": features.unaligned,
            "notes": features.notes,
            "words": words_to_json(features.words),
            "timings": prepared.timings,
            "bilabials_closed": frames.bilabials_closed,
        }
        if prepared.emotion is not None:
            emotion = prepared.emotion
            metadata["emotion"] = emotion.metadata(None if emotion.track.is_neutral or emotion.strength == 0
                                                   else drawn_by)  # fmt: skip
        return Animation(
            fps=fps,
            duration=prepared.audio.duration,
            template=self.template,
            weights=weights,
            weight_names=names if weights is not None else [],
            offsets_=offsets,
            words=features.words,
            model_id=model_id,
            metadata=metadata,
        )

    def finish_frames(self, output: np.ndarray, *, backend: str, space: str, names: Sequence[str],
                      phones: Sequence[Phone], duration: float, fps: float, blinks: bool = False, seed: int = 0,
                      count_span: tuple[float, float] | None = None,
                      emotion: np.ndarray | None = None) -> Frames:  # fmt: skip
        """A backend's raw output (T × D) as final frames: the one finishing step of offline requests (``finish``)
        and of every window of a stream (the gRPC front end), so both give the same numbers.

        Weights are clipped to [0, 1]; the model's get the lips shut over the bilabials of ``phones`` (when
        ``close_bilabials``) and, when asked, seeded blinks. Offsets come back as T × V × 3. ``count_span``:
        count only the closures whose middle lies in it (seconds; a stream window's emitted frames).
        ``emotion`` (T × 10): add the rig's expressions (for a model without the emotion input), before the lips
        are shut, so the closures hold.
        """
        if space != "weights":
            return Frames(None, output.reshape(output.shape[0], -1, 3).astype(np.float32))
        weights = np.clip(output, 0.0, 1.0).astype(np.float32)
        if emotion is not None and emotion.any():
            from .teacher.expressions import apply_emotion

            weights = apply_emotion(weights, names, emotion)
        closed = 0
        if backend == "model" and self.settings.close_bilabials:
            from .teacher.constraints import close_lips_at_bilabials

            weights, closed = close_lips_at_bilabials(weights, names, phones, duration, fps, count_span=count_span)
        if blinks:
            from .teacher.blinks import add_blinks

            weights = add_blinks(weights, list(names), fps, seed=seed)
        return Frames(weights, None, closed)

    def run(self, request: AnimateRequest) -> Animation:
        prepared = self.prepare(request)
        return self.finish(prepared, self.infer([prepared])[0])

    # --- helpers -------------------------------------------------------------------------------------------

    @staticmethod
    def emotion_of(request: AnimateRequest, audio: Audio, features: ClipFeatures, fps: float) -> Emotion:
        """The request's emotion as frames at the backend's rate; ``auto`` reads it from the voice and words.
        (``prepare`` calls it; a benchmark may call it to try emotions on one set of features.)"""
        strength = check_strength(request.emotion_strength)
        track = parse_emotion(request.emotion, audio.duration)
        source: EmotionSource = "request"
        if track == AUTO:
            from .emotion_auto import infer_emotion

            track = infer_emotion(audio, features.words, features.phones, features.mel, fps)
            source = "auto"
        elif track.is_neutral:
            source = "neutral"
        return Emotion(track, source, strength, track.frames(features.n_frames, fps, strength))

    def emotion_drawn_by(self, backend: str) -> str | None:
        """Who draws an emotion on a backend's output, offline and streamed: the network (its emotion input), the
        rig (its expressions on the output: the procedural backend, or a model without that input), or nobody (a
        vertex-space model has no ARKit channels to put an expression on)."""
        if backend == "procedural":
            return "rig"
        if self.predictor.n_emotions > 0:
            return "network"
        return "rig" if self.predictor.card.output_space == "weights" else None

    @staticmethod
    def _words(words: str | Sequence | None, duration: float) -> list[Word] | None:
        if words is None or (isinstance(words, str) and not words.strip()):
            return None
        if isinstance(words, Sequence) and not isinstance(words, str) and words and isinstance(words[0], Word):
            words = [w.__dict__ for w in words]  # type: ignore[union-attr]
        return parse_words(words, duration)  # type: ignore[arg-type]

    @staticmethod
    def _teacher_style(spec: StyleSpec):
        """A teacher style: a name, or a convex mix whose numeric parameters are blended."""
        from .teacher.styles import TEACHER_STYLES

        names = list(TEACHER_STYLES)
        if spec is None or (isinstance(spec, str) and not spec.strip()):
            return TEACHER_STYLES["neutral"] if "neutral" in TEACHER_STYLES else TEACHER_STYLES[names[0]]
        mix = style_vector(names, spec)
        base = TEACHER_STYLES[names[int(np.argmax(mix))]]
        blended = {}
        for f in fields(base):
            values = [getattr(TEACHER_STYLES[n], f.name) for n in names]
            if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
                blended[f.name] = float(np.dot(mix, values))
        if not blended:
            raise UnknownStyleError("teacher styles cannot be mixed")
        return replace(base, **blended)


def _frames(prepared: Prepared) -> np.ndarray | None:
    """The emotion frames of a prepared request (None: neutral)."""
    e = prepared.emotion
    return None if e is None or not e.frames.any() else e.frames
