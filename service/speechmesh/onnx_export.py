"""Export a model directory to ONNX (dynamic batch and time axes) and run it with ONNX Runtime.

Running needs only onnxruntime; exporting needs torch (the training extra), imported when an export is asked for.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import ModelDirError
from .modeldir import ONNX_FILE, WEIGHTS_FILE, load_model_dir

if TYPE_CHECKING:
    import torch

    from .model import JointAudioTextModel

INPUT_NAMES = ["mel", "text", "style", "lengths", "text_present", "emotion"]  # "emotion" only where n_emotions > 0
OUTPUT_NAMES = ["output"]


def example_inputs(model: JointAudioTextModel, batch: int = 2, frames: int = 50) -> tuple[torch.Tensor, ...]:
    import torch

    cfg = model.cfg
    inputs = (
        torch.zeros(batch, frames, cfg.n_mels),
        torch.zeros(batch, frames, cfg.text_dim),
        torch.full((batch, cfg.n_styles), 1.0 / cfg.n_styles),
        torch.full((batch,), frames, dtype=torch.int64),
        torch.ones(batch),
    )
    return (*inputs, torch.zeros(batch, frames, cfg.n_emotions)) if cfg.n_emotions else inputs


def export_onnx(model_dir: str | Path, out: str | Path | None = None) -> Path:
    """Write ``model.onnx`` beside the weights (or to ``out``), stamped with the weights' digest; return its path."""
    model, _ = load_model_dir(model_dir)
    path = export_model(model, Path(out) if out else Path(model_dir) / ONNX_FILE)
    stamp_weights_digest(path, model_dir)
    return path


def export_model(model: JointAudioTextModel, path: Path, contract_fusion: bool = True) -> Path:
    """Export a loaded model to ``path``; ``contract_fusion=False`` keeps the tensor fusion's outer product in the
    graph (the graph before ``OuterProductLinear`` contracted it; benchmarks/model_stage.py compares the two)."""
    import torch

    dynamic = {
        "mel": {0: "batch", 1: "frames"},
        "text": {0: "batch", 1: "frames"},
        "style": {0: "batch"},
        "lengths": {0: "batch"},
        "text_present": {0: "batch"},
        "emotion": {0: "batch", 1: "frames"},
        "output": {0: "batch", 1: "frames"},
    }
    inputs = example_inputs(model)
    names = INPUT_NAMES[: len(inputs)]
    dynamic = {k: v for k, v in dynamic.items() if k in names or k in OUTPUT_NAMES}
    fc_in = model.decoder.fc_in
    contract = getattr(fc_in, "contract_in_export", None)
    if contract is not None:
        fc_in.contract_in_export = contract_fusion
    try:
        with warnings.catch_warnings(), torch.no_grad():
            # The TorchScript exporter handles LSTMs with dynamic lengths; its deprecation notice is noise here.
            warnings.simplefilter("ignore")
            torch.onnx.export(
                model,
                inputs,
                str(path),
                input_names=names,
                output_names=OUTPUT_NAMES,
                dynamic_axes=dynamic,
                opset_version=17,
                dynamo=False,
            )
    finally:
        if contract is not None:
            fc_in.contract_in_export = contract
    return path


# Execution providers in order of preference; e.g. ("CUDAExecutionProvider", "CPUExecutionProvider") on a GPU.
DEFAULT_PROVIDERS: tuple[str, ...] = ("CPUExecutionProvider",)


class OnnxRunner:
    """The exported network under ONNX Runtime; same call as the torch model, numpy in and out."""

    def __init__(self, path: str | Path, threads: int = 1, providers: Sequence[str] = DEFAULT_PROVIDERS) -> None:
        import onnxruntime as ort

        if not Path(path).is_file():
            raise ModelDirError(f"{path} is missing; run `speechmesh export-onnx MODEL_DIR` first.")
        available = ort.get_available_providers()
        unknown = [p for p in providers if p not in available]
        if unknown or not providers:
            raise ModelDirError(f"ONNX Runtime here has no {', '.join(unknown) or 'provider named'}; it has "
                                f"{', '.join(available)} (the CUDA provider needs the onnxruntime-gpu package).")  # fmt: skip
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(path), opts, providers=list(providers))
        self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        # Ablations drop an input the graph never reads (audio-only has no text), so feed only what it takes.
        self.inputs = {i.name for i in self.session.get_inputs()}
        shapes = {i.name: i.shape for i in self.session.get_inputs()}
        self.emotion_dim = int(shapes["emotion"][-1]) if "emotion" in shapes else 0

    def __call__(
        self,
        mel: np.ndarray,
        text: np.ndarray,
        style: np.ndarray,
        lengths: np.ndarray,
        text_present: np.ndarray,
        emotion: np.ndarray | None = None,
    ) -> np.ndarray:
        """The network's output (B × T × O); ``emotion`` (B × T × 10) None: neutral, where the graph takes one."""
        if emotion is None and "emotion" in self.inputs:
            emotion = np.zeros((*mel.shape[:2], self.emotion_dim), np.float32)
        feeds = {
            "mel": mel.astype(np.float32),
            "text": text.astype(np.float32),
            "style": style.astype(np.float32),
            "lengths": lengths.astype(np.int64),
            "text_present": text_present.astype(np.float32),
            "emotion": None if emotion is None else emotion.astype(np.float32),
        }
        return self.session.run(OUTPUT_NAMES, {k: v for k, v in feeds.items() if k in self.inputs})[0]


WEIGHTS_DIGEST_KEY = "speechmesh_weights_sha256"  # the graph's metadata: which weights it was exported from


def weights_digest(model_dir: str | Path) -> str:
    import hashlib

    return hashlib.sha256((Path(model_dir) / WEIGHTS_FILE).read_bytes()).hexdigest()


def stamp_weights_digest(graph: str | Path, model_dir: str | Path) -> None:
    """Record in the graph which weights it came from, so a server can refuse a graph left behind by a retrain."""
    import onnx

    proto = onnx.load(str(graph))
    onnx.helper.set_model_props(proto, {WEIGHTS_DIGEST_KEY: weights_digest(model_dir)})
    onnx.save(proto, str(graph))
