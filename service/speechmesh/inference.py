"""Run a trained model on prepared features, with torch or ONNX Runtime, one clip or a padded batch."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from .features import ClipFeatures
from .model import JointAudioTextModel
from .modeldir import CARD_FILE, ONNX_FILE, WEIGHTS_FILE, ModelCard, load_model_dir
from .onnx_export import DEFAULT_PROVIDERS, OnnxRunner, export_onnx

Engine = Literal["onnx", "torch"]


@dataclass
class BatchInputs:
    mel: np.ndarray  # B × T × 128
    text: np.ndarray  # B × T × D
    style: np.ndarray  # B × S
    lengths: np.ndarray  # B, int64
    text_present: np.ndarray  # B


def collate(items: Sequence[tuple[ClipFeatures, np.ndarray]]) -> BatchInputs:
    """Pad clips at the end to the longest; the model masks the padding exactly."""
    lengths = np.array([f.n_frames for f, _ in items], dtype=np.int64)
    t = int(lengths.max())
    b = len(items)
    mel = np.zeros((b, t, items[0][0].mel.shape[1]), np.float32)
    text = np.zeros((b, t, items[0][0].text.shape[1]), np.float32)
    for i, (f, _) in enumerate(items):
        mel[i, : f.n_frames] = f.mel
        text[i, : f.n_frames] = f.text
    style = np.stack([s for _, s in items]).astype(np.float32)
    present = np.array([1.0 if f.text_present else 0.0 for f, _ in items], np.float32)
    return BatchInputs(mel, text, style, lengths, present)


def run_torch(model: JointAudioTextModel, batch: BatchInputs) -> np.ndarray:
    with torch.inference_mode():
        out = model(
            torch.from_numpy(batch.mel),
            torch.from_numpy(batch.text),
            torch.from_numpy(batch.style),
            torch.from_numpy(batch.lengths),
            torch.from_numpy(batch.text_present),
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


class Predictor:
    """A loaded model directory; ``engine="onnx"`` (the serving default) needs ``model.onnx`` beside it."""

    def __init__(self, model_dir: str | Path, engine: Engine = "onnx", threads: int = 1,
                 providers: Sequence[str] | None = None) -> None:  # fmt: skip
        self.model, self.card = load_model_dir(model_dir)
        self.engine = engine
        self._onnx = None
        if engine == "onnx":
            onnx_path = Path(model_dir) / ONNX_FILE
            if not onnx_path.is_file():
                onnx_path = onnx_cache_path(model_dir)
                if not onnx_path.is_file():
                    onnx_path.parent.mkdir(parents=True, exist_ok=True)
                    tmp = onnx_path.with_suffix(f".{os.getpid()}.tmp")
                    export_onnx(model_dir, tmp)
                    tmp.replace(onnx_path)
            self._onnx = OnnxRunner(onnx_path, threads=threads, providers=providers or DEFAULT_PROVIDERS)

    @property
    def model_card(self) -> ModelCard:
        return self.card

    def run_batch(self, batch: BatchInputs) -> np.ndarray:
        if self._onnx is not None:
            return self._onnx(batch.mel, batch.text, batch.style, batch.lengths, batch.text_present)
        return run_torch(self.model, batch)

    def predict_many(self, items: Sequence[tuple[ClipFeatures, np.ndarray]]) -> list[np.ndarray]:
        """One output (T_i × D) per (features, style vector), computed as one padded batch."""
        batch = collate(items)
        out = self.run_batch(batch)
        return [out[i, : int(n)] for i, n in enumerate(batch.lengths)]

    def predict(self, features: ClipFeatures, style: np.ndarray) -> np.ndarray:
        return self.predict_many([(features, style)])[0]
