"""A model directory: ``model.safetensors`` (weights), ``model.json`` (the card), optionally ``model.onnx``.

The card says everything a server needs to use the weights without the training code: architecture, frame
rate, output space and basis names, the template the outputs belong to, style names and the text model. Reading a
card needs no torch (a server runs the ONNX graph); loading or saving the weights as a network does.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import ModelDirError
from .model_config import TRAINING_ONLY_KEYS, ModelConfig

if TYPE_CHECKING:
    from .model import JointAudioTextModel

CARD_FORMAT = "speechmesh-model/1"
WEIGHTS_FILE = "model.safetensors"
CARD_FILE = "model.json"
ONNX_FILE = "model.onnx"


@dataclass
class ModelCard:
    """What ``model.json`` holds."""

    id: str
    config: ModelConfig
    fps: float = 25.0
    output_space: str = "weights"  # "weights" (basis weights) or "offsets" (3V vertex offsets)
    basis_names: list[str] = field(default_factory=list)
    template: str | None = "default"  # "default" = speechmesh's own head; else a path or dataset subject
    styles: list[str] = field(default_factory=list)
    text_model: str = "minilm"
    training: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["config"] = self.config.to_dict()
        return {"format": CARD_FORMAT, **d}

    def training_runs(self) -> list[dict[str, Any]]:
        """The training runs this model descends from, oldest first: a warm-started run keeps the card's training
        of the model it started from as ``init_training``."""
        runs, t = [], self.training
        while t:
            runs.append(t)
            t = t.get("init_training") or {}
        return runs[::-1]

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> ModelCard:
        d = dict(d)
        if d.pop("format", CARD_FORMAT) != CARD_FORMAT:
            raise ModelDirError(f"model.json is not a {CARD_FORMAT} card")
        config = dict(d["config"])
        training = dict(d.get("training") or {})
        for key in TRAINING_ONLY_KEYS:  # older cards kept training settings in the architecture config
            if key in config:
                training.setdefault(key, config.pop(key))
        d["config"] = ModelConfig.from_dict(config)
        d["training"] = training
        return cls(**d)


def require_torch(what: str) -> None:
    """Raise a ModelDirError that says how to get torch, for the jobs that need the network itself."""
    try:
        import torch  # noqa: F401
    except ImportError:
        raise ModelDirError(
            f"{what} needs PyTorch, which the serving install leaves out; install the training extra "
            "(pip install 'speechmesh[train]'; `make test` does)."
        ) from None


def save_model_dir(path: str | Path, model: JointAudioTextModel, card: ModelCard) -> Path:
    from safetensors.torch import save_file

    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(out / WEIGHTS_FILE), metadata={"model_id": card.id})
    write_card(out, card)
    return out


def write_card(path: str | Path, card: ModelCard) -> None:
    (Path(path) / CARD_FILE).write_text(json.dumps(card.to_json(), indent=2) + "\n")


def read_card(path: str | Path) -> ModelCard:
    card_path = Path(path) / CARD_FILE
    if not card_path.is_file():
        raise ModelDirError(f"{card_path} is missing; a model directory needs {CARD_FILE} and {WEIGHTS_FILE}.")
    try:
        return ModelCard.from_json(json.loads(card_path.read_text()))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ModelDirError(f"{card_path} is not a valid model card: {exc}") from None


def weights_path(path: str | Path) -> Path:
    """The directory's weights file; ModelDirError when it is missing."""
    weights = Path(path) / WEIGHTS_FILE
    if not weights.is_file():
        raise ModelDirError(f"{weights} is missing; train a model or point at a model directory.")
    return weights


def load_model_dir(path: str | Path) -> tuple[JointAudioTextModel, ModelCard]:
    """Load weights and card; the model comes back in eval mode on CPU (needs torch: ``speechmesh[train]``)."""
    require_torch(f"loading the weights of {path} as a network")
    from safetensors.torch import load_file

    from .model import JointAudioTextModel

    card = read_card(path)
    weights = weights_path(path)
    model = JointAudioTextModel(card.config)
    try:
        model.load_state_dict(load_file(str(weights)))
    except RuntimeError as exc:
        raise ModelDirError(f"{weights} does not match the architecture in {CARD_FILE}: {exc}") from None
    model.eval()
    return model, card
