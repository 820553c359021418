"""The network's architecture as data: every dimension of the joint audio-text model, validated, with no torch.

A model card (``modeldir.ModelCard``) holds one, so a server reads a model directory and runs its ONNX graph
without importing the training code; ``model.JointAudioTextModel`` builds the network from it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Literal

Modalities = Literal["audio+text", "audio", "text"]
Fusion = Literal["tensor", "concat"]
MODALITIES: tuple[str, ...] = ("audio+text", "audio", "text")
FUSIONS: tuple[str, ...] = ("tensor", "concat")

# Keys older model cards keep in their architecture config that are training settings (training.TrainSettings);
# read and set aside, so that every shipped model.json still loads.
TRAINING_ONLY_KEYS: tuple[str, ...] = ("text_dropout",)


@dataclass
class ModelConfig:
    """Every dimension of the network, and nothing about how it is trained; defaults are the paper's (with a
    384-d MiniLM text model). ``training.TrainSettings`` holds the training side (e.g. modality dropout)."""

    n_mels: int = 128  # mel bands per audio frame (the input's last axis)
    text_dim: int = 384  # per-frame text input: word vectors (GPT-2 small: 768), then phone_dim phone shares
    phone_dim: int = 0  # the last columns of the text input: phone identity and timing (text_features.PHONES)
    n_styles: int = 6  # one-hot speaking styles (the paper's six BIWI training subjects)
    n_emotions: int = 0  # per-frame emotion input (emotion.EMOTIONS, 0–1 each); 0: a model without one
    output_dim: int = 52  # 3V for vertex offsets (BIWI: 70110), K for basis weights
    conv_channels: int = 128  # filters of each dilated temporal convolution (the paper's 128)
    conv_kernel: int = 3  # frames each convolution spans (odd, so that the output keeps the input's length)
    conv_dilations: tuple[int, ...] = (1, 2, 4, 8)  # one residual convolution per dilation, in order
    audio_dim: int = 128  # FC after the style concatenation: H^a
    text_hidden: int = 128  # the text branch's first FC
    text_dim_out: int = 64  # the text branch's second FC and LSTM: H^l
    decoder_dim: int = 128  # the decoder's FC on the fused features
    decoder_lstm_hidden: int = 128  # units per direction of each decoder BiLSTM
    decoder_lstm_layers: int = 2  # stacked decoder BiLSTMs
    leaky_slope: float = 0.01  # PyTorch's LeakyReLU default; the paper does not state one
    modalities: Modalities = "audio+text"  # ablation: which branches exist ("audio" or "text" drops the other)
    fusion: Fusion = "tensor"  # how the two branches meet: the paper's outer product, or a plain concatenation

    def __post_init__(self) -> None:
        problems = []
        if self.modalities not in MODALITIES:
            problems.append(f"modalities must be one of {', '.join(map(repr, MODALITIES))}, got {self.modalities!r}")
        if self.fusion not in FUSIONS:
            problems.append(f"fusion must be one of {', '.join(map(repr, FUSIONS))}, got {self.fusion!r}")
        for name in ("n_mels", "text_dim", "n_styles", "output_dim", "conv_channels", "conv_kernel", "audio_dim",
                     "text_hidden", "text_dim_out", "decoder_dim", "decoder_lstm_hidden", "decoder_lstm_layers"):  # fmt: skip
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                problems.append(f"{name} must be a positive integer, got {value!r}")
        if not _is_int(self.n_emotions) or self.n_emotions < 0:
            problems.append(f"n_emotions must be a non-negative integer, got {self.n_emotions!r}")
        if not _is_int(self.phone_dim) or self.phone_dim < 0:
            problems.append(f"phone_dim must be a non-negative integer, got {self.phone_dim!r}")
        elif _is_int(self.text_dim) and self.phone_dim > self.text_dim:
            problems.append(
                f"phone_dim ({self.phone_dim}) cannot exceed text_dim ({self.text_dim}): they are its last columns"
            )
        if _is_int(self.conv_kernel) and self.conv_kernel % 2 == 0:
            problems.append(
                f"conv_kernel must be odd (an even one would shift and shorten the frames), got {self.conv_kernel}"
            )
        if isinstance(self.conv_dilations, (str, bytes)) or not all(
            _is_int(d) and d >= 1 for d in _iterable(self.conv_dilations)
        ):
            problems.append(f"conv_dilations must be positive integers, got {self.conv_dilations!r}")
        else:
            self.conv_dilations = tuple(self.conv_dilations)
        if (
            isinstance(self.leaky_slope, bool)
            or not isinstance(self.leaky_slope, (int, float))
            or not (0 <= self.leaky_slope <= 1)
        ):
            problems.append(f"leaky_slope must be a number in [0, 1], got {self.leaky_slope!r}")
        if problems:
            raise ValueError("invalid model config: " + "; ".join(problems) + ".")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["conv_dilations"] = list(self.conv_dilations)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        """The config from a model card's ``config``; training-only keys of older cards are ignored."""
        d = {k: v for k, v in d.items() if k not in TRAINING_ONLY_KEYS}
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown model config fields: {', '.join(unknown)}")
        return cls(**d)  # __post_init__ turns the card's list of dilations back into a tuple

    @property
    def fused_dim(self) -> int:
        """Features per frame that the decoder takes from the fusion."""
        if self.modalities == "audio":
            return self.audio_dim
        if self.modalities == "text":
            return self.text_dim_out + self.n_styles
        if self.fusion == "tensor":
            return (self.audio_dim + 1) * (self.text_dim_out + 1)
        return self.audio_dim + self.text_dim_out


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _iterable(value: object) -> tuple:
    try:
        return tuple(value)  # type: ignore[arg-type]
    except TypeError:
        return (None,)
