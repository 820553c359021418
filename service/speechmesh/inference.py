"""Run a trained model on prepared features, with ONNX Runtime (serving; no torch) or torch, one clip or a padded batch."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from .errors import ModelDirError
from .features import ClipFeatures
from .modeldir import (
    CARD_FILE,
    ONNX_FILE,
    WEIGHTS_FILE,
    ModelCard,
    load_model_dir,
    read_card,
    require_torch,
    weights_path,
)
from .onnx_export import DEFAULT_PROVIDERS, WEIGHTS_DIGEST_KEY, OnnxRunner, weights_digest

if TYPE_CHECKING:
    from .model import JointAudioTextModel

Engine = Literal["onnx", "torch", "card"]


@dataclass
class BatchInputs:
    mel: np.ndarray  # B × T × 128
    text: np.ndarray  # B × T × D
    style: np.ndarray  # B × S
    lengths: np.ndarray  # B, int64
    text_present: np.ndarray  # B
    emotion: np.ndarray | None = None  # B × T × 10 (emotion.EMOTIONS); None: neutral


# One clip for the network: its features, its style vector (S) and optionally its emotion per frame (T × 10).
Item = tuple[ClipFeatures, np.ndarray] | tuple[ClipFeatures, np.ndarray, "np.ndarray | None"]


def collate(items: Sequence[Item]) -> BatchInputs:
    """Pad clips at the end to the longest; the model masks the padding exactly."""
    lengths = np.array([item[0].n_frames for item in items], dtype=np.int64)
    t = int(lengths.max())
    b = len(items)
    mel = np.zeros((b, t, items[0][0].mel.shape[1]), np.float32)
    text = np.zeros((b, t, items[0][0].text.shape[1]), np.float32)
    emotions = [item[2] if len(item) > 2 else None for item in items]
    emotion = None
    if any(e is not None for e in emotions):
        emotion = np.zeros((b, t, next(e for e in emotions if e is not None).shape[1]), np.float32)
    for i, item in enumerate(items):
        f = item[0]
        mel[i, : f.n_frames] = f.mel
        text[i, : f.n_frames] = f.text
        if emotion is not None and emotions[i] is not None:
            emotion[i, : f.n_frames] = emotions[i][: f.n_frames]
    style = np.stack([item[1] for item in items]).astype(np.float32)
    present = np.array([1.0 if item[0].text_present else 0.0 for item in items], np.float32)
    return BatchInputs(mel, text, style, lengths, present, emotion)


def run_torch(model: JointAudioTextModel, batch: BatchInputs) -> np.ndarray:
    import torch

    with torch.inference_mode():
        out = model(
            torch.from_numpy(batch.mel),
            torch.from_numpy(batch.text),
            torch.from_numpy(batch.style),
            torch.from_numpy(batch.lengths),
            torch.from_numpy(batch.text_present),
            None if batch.emotion is None else torch.from_numpy(batch.emotion),
        )
    return out.numpy()


def onnx_cache_path(model_dir: str | Path) -> Path:
    """Where a model directory without ``model.onnx`` gets its export (the package folder may be read-only).

    Keyed by the weights' and card's contents, so a retrained model never reuses a stale graph.
    """
    digest = hashlib.sha1()
    for name in (WEIGHTS_FILE, CARD_FILE):
        digest.update((Path(model_dir) / name).read_bytes())
    root = Path(os.environ.get("SPEECHMESH_CACHE", Path.home() / ".cache" / "speechmesh"))
    return root / "onnx" / f"{digest.hexdigest()[:16]}.onnx"


def onnx_graph_path(model_dir: str | Path) -> Path:
    """The ONNX graph of a model directory: its own ``model.onnx`` (the bundled model ships one), else the cached
    export, made here on first use (that needs torch, so a serving install wants the graph beside the weights)."""
    own = Path(model_dir) / ONNX_FILE
    if own.is_file():
        return own
    cached = onnx_cache_path(model_dir)
    if not cached.is_file():
        require_torch(f"exporting {model_dir} to ONNX (or put {ONNX_FILE} there: `speechmesh export-onnx`)")
        from .onnx_export import export_onnx

        cached.parent.mkdir(parents=True, exist_ok=True)
        tmp = cached.with_suffix(f".{os.getpid()}.tmp")
        export_onnx(model_dir, tmp)
        tmp.replace(cached)
    return cached


class Predictor:
    """A loaded model directory. ``engine="onnx"`` (the serving default) reads only the card and runs the ONNX graph;
    ``engine="torch"`` loads the network (needs the training extra); ``engine="card"`` reads the card alone, for a
    process that prepares requests but never runs the network (the service's preprocessing workers)."""

    def __init__(self, model_dir: str | Path, engine: Engine = "onnx", threads: int = 1,
                 providers: Sequence[str] | None = None) -> None:  # fmt: skip
        self.engine = engine
        self.model: JointAudioTextModel | None = None
        self._onnx: OnnxRunner | None = None
        if engine == "onnx":
            self.card = read_card(model_dir)
            weights = weights_path(model_dir)
            graph = onnx_graph_path(model_dir)
            self._onnx = OnnxRunner(graph, threads=threads, providers=providers or DEFAULT_PROVIDERS)
            # A cached export is keyed by the weights' bytes; only the directory's own graph can be stale.
            own = graph == Path(model_dir) / ONNX_FILE
            stamped = self._onnx.metadata.get(WEIGHTS_DIGEST_KEY) if own else None
            if stamped is not None and stamped != weights_digest(model_dir):
                raise ModelDirError(
                    f"{graph} was exported from other weights than {weights}; export it again "
                    "(speechmesh export-onnx MODEL_DIR, with the training extra) or remove it."
                )
        elif engine == "card":
            self.card = read_card(model_dir)
        else:
            self.model, self.card = load_model_dir(model_dir)

    @property
    def model_card(self) -> ModelCard:
        return self.card

    def run_batch(self, batch: BatchInputs) -> np.ndarray:
        if self._onnx is not None:
            return self._onnx(batch.mel, batch.text, batch.style, batch.lengths, batch.text_present, batch.emotion)
        if self.model is None:
            raise RuntimeError("this Predictor reads only the model card (engine='card'); it cannot run the network")
        return run_torch(self.model, batch)

    @property
    def n_emotions(self) -> int:
        """Emotions the network takes per frame (0: a model trained without the emotion input)."""
        return self.card.config.n_emotions

    def predict_many(self, items: Sequence[Item]) -> list[np.ndarray]:
        """One output (T_i × D) per (features, style vector[, emotion frames]), computed as one padded batch."""
        batch = collate(items)
        out = self.run_batch(batch)
        return [out[i, : int(n)] for i, n in enumerate(batch.lengths)]

    def predict(self, features: ClipFeatures, style: np.ndarray, emotion: np.ndarray | None = None) -> np.ndarray:
        return self.predict_many([(features, style, emotion)])[0]
