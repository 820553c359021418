"""Check an ONNX export against the torch model it came from: the same padded batch through both engines.

Its own module because it needs both sides: the torch runner (``inference``, which itself uses the ONNX runner to
serve) and the ONNX runner (``onnx_export``); living in either would make the two import each other.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .inference import BatchInputs, run_torch
from .modeldir import load_model_dir
from .onnx_export import OnnxRunner


def parity_check(model_dir: str | Path, onnx_path: str | Path, frames: tuple[int, ...] = (37, 120)) -> float:
    """Max abs difference between torch and ONNX Runtime on a random padded batch of two lengths."""
    model, _ = load_model_dir(model_dir)
    cfg = model.cfg
    rng = np.random.default_rng(0)
    t = max(frames)
    batch = BatchInputs(
        mel=(rng.standard_normal((len(frames), t, cfg.n_mels)) * 20 - 40).astype(np.float32),
        text=rng.standard_normal((len(frames), t, cfg.text_dim)).astype(np.float32),
        style=np.full((len(frames), cfg.n_styles), 1.0 / cfg.n_styles, np.float32),
        lengths=np.array(frames, np.int64),
        text_present=np.ones(len(frames), np.float32),
        emotion=rng.uniform(0, 1, (len(frames), t, cfg.n_emotions)).astype(np.float32) if cfg.n_emotions else None,
    )
    ref = run_torch(model, batch)
    got = OnnxRunner(onnx_path)(batch.mel, batch.text, batch.style, batch.lengths, batch.text_present, batch.emotion)
    return float(np.abs(ref - got).max())
