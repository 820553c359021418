"""The joint audio-text model of Fan et al. 2022 (§3, §4.2.2), one config object and one module.

    mel (T×128) ─ 4 dilated temporal convs (residual, LeakyReLU) ─┬─ concat one-hot style ─ FC 128 ─ H^a
    word vectors (T×D) ─ FC 128 ─ LeakyReLU ─ FC 64 ─ LSTM 64 ──────────────────────────────────── H^l
    H^m = [H^a; 1] ⊗ [H^l; 1]   (129 × 65 = 8385 per frame)
    H^m ─ FC 128 ─ BiLSTM 128 ─ BiLSTM 128 ─ FC out  (vertex offsets 3V, or basis weights K)

Reading of the paper's "128 filters of size 3 × 3": the convolutions are temporal (§3.3, eq. 1 sums over
time steps only), so each filter spans 3 frames with dilation l and all 128 input channels (the mel bands,
then the previous layer's 128 filters). A 2-D 3×3 kernel over (time, mel) would leave 128 × 128 maps per
frame, which the following 128-unit FC layer and the residual connections could not take as described.

Batches hold sequences of different lengths, padded at the end. Every layer is masked so that a padded
sequence gives exactly the numbers of the same sequence alone: convolutions see zeros past the end (as
their own zero padding would), and the backward LSTM direction runs over each sequence reversed within its
own length (a gather, which also exports to ONNX, unlike packed sequences).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Literal

import torch
from torch import nn
from torch.nn import functional as F

Modalities = Literal["audio+text", "audio", "text"]
Fusion = Literal["tensor", "concat"]


@dataclass
class ModelConfig:
    """Every dimension of the network; defaults are the paper's (with a 384-d MiniLM text model)."""

    n_mels: int = 128
    text_dim: int = 384  # per-frame text input: word vectors (GPT-2 small: 768), then phone_dim phone shares
    phone_dim: int = 0  # the last columns of the text input: phone identity and timing (text_features.PHONES)
    n_styles: int = 6  # one-hot speaking styles (the paper's six BIWI training subjects)
    output_dim: int = 52  # 3V for vertex offsets (BIWI: 70110), K for basis weights
    conv_channels: int = 128
    conv_kernel: int = 3
    conv_dilations: tuple[int, ...] = (1, 2, 4, 8)
    audio_dim: int = 128  # FC after the style concatenation: H^a
    text_hidden: int = 128
    text_dim_out: int = 64  # FC and LSTM: H^l
    decoder_dim: int = 128
    decoder_lstm_hidden: int = 128
    decoder_lstm_layers: int = 2
    leaky_slope: float = 0.01  # PyTorch's LeakyReLU default; the paper does not state one
    modalities: Modalities = "audio+text"
    fusion: Fusion = "tensor"
    # Modality dropout: the chance, per training sequence, that the text branch is blanked so the same
    # model also serves requests without a transcript.
    text_dropout: float = 0.3

    def to_dict(self) -> dict:
        d = asdict(self)
        d["conv_dilations"] = list(self.conv_dilations)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown model config fields: {', '.join(unknown)}")
        d = dict(d)
        if "conv_dilations" in d:
            d["conv_dilations"] = tuple(d["conv_dilations"])
        return cls(**d)

    @property
    def fused_dim(self) -> int:
        if self.modalities == "audio":
            return self.audio_dim
        if self.modalities == "text":
            return self.text_dim_out + self.n_styles
        if self.fusion == "tensor":
            return (self.audio_dim + 1) * (self.text_dim_out + 1)
        return self.audio_dim + self.text_dim_out


def sequence_mask(lengths: torch.Tensor, max_len: int) -> torch.Tensor:
    """B lengths → B × T float mask, 1 inside each sequence."""
    steps = torch.arange(max_len, device=lengths.device).unsqueeze(0)
    return (steps < lengths.unsqueeze(1)).to(torch.float32)


def reverse_within_length(x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Reverse each B × T × C sequence within its own length, leaving the padding in place."""
    t = x.shape[1]
    steps = torch.arange(t, device=x.device).unsqueeze(0)
    rev = lengths.unsqueeze(1) - 1 - steps
    index = torch.where(rev >= 0, rev, steps)
    return torch.gather(x, 1, index.unsqueeze(-1).expand(-1, -1, x.shape[2]))


class AudioEncoder(nn.Module):
    """Four dilated temporal convolutions with residual connections, then style concat and FC (§3.3)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.input = nn.Identity() if cfg.n_mels == cfg.conv_channels else nn.Linear(cfg.n_mels, cfg.conv_channels)
        self.convs = nn.ModuleList(
            nn.Conv1d(
                cfg.conv_channels,
                cfg.conv_channels,
                cfg.conv_kernel,
                dilation=d,
                padding=d * (cfg.conv_kernel - 1) // 2,
            )
            for d in cfg.conv_dilations
        )
        self.slope = cfg.leaky_slope
        self.fc = nn.Linear(cfg.conv_channels + cfg.n_styles, cfg.audio_dim)

    def forward(self, mel: torch.Tensor, style: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        m = mask.unsqueeze(-1)
        x = self.input(mel) * m  # B × T × C
        h = x.transpose(1, 2)
        mc = m.transpose(1, 2)
        for conv in self.convs:
            h = (h + F.leaky_relu(conv(h), self.slope)) * mc
        h = h.transpose(1, 2)
        style_frames = style.unsqueeze(1).expand(-1, h.shape[1], -1)
        return self.fc(torch.cat([h, style_frames], dim=-1)) * m


class TextEncoder(nn.Module):
    """FC 128, LeakyReLU, FC 64, LSTM 64 over the frame-aligned word vectors (§3.4)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.fc1 = nn.Linear(cfg.text_dim, cfg.text_hidden)
        self.fc2 = nn.Linear(cfg.text_hidden, cfg.text_dim_out)
        self.lstm = nn.LSTM(cfg.text_dim_out, cfg.text_dim_out, batch_first=True)
        self.slope = cfg.leaky_slope

    def forward(self, text: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self.fc2(F.leaky_relu(self.fc1(text), self.slope))
        h, _ = self.lstm(h)  # forward in time only: padding at the end cannot reach valid frames
        return h * mask.unsqueeze(-1)


class BiLSTM(nn.Module):
    """A bidirectional LSTM layer whose backward pass is exact for end-padded batches."""

    def __init__(self, input_size: int, hidden: int) -> None:
        super().__init__()
        self.forward_lstm = nn.LSTM(input_size, hidden, batch_first=True)
        self.backward_lstm = nn.LSTM(input_size, hidden, batch_first=True)

    def forward(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        fwd, _ = self.forward_lstm(x)
        bwd, _ = self.backward_lstm(reverse_within_length(x, lengths))
        return torch.cat([fwd, reverse_within_length(bwd, lengths)], dim=-1)


class Decoder(nn.Module):
    """FC 128, two bidirectional LSTMs of 128, FC to the output space (eq. 3)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.fc_in = nn.Linear(cfg.fused_dim, cfg.decoder_dim)
        sizes = [cfg.decoder_dim] + [2 * cfg.decoder_lstm_hidden] * (cfg.decoder_lstm_layers - 1)
        self.lstms = nn.ModuleList(BiLSTM(s, cfg.decoder_lstm_hidden) for s in sizes)
        self.fc_out = nn.Linear(2 * cfg.decoder_lstm_hidden, cfg.output_dim)

    def forward(self, fused: torch.Tensor, lengths: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self.fc_in(fused)
        for lstm in self.lstms:
            h = lstm(h, lengths)
        return self.fc_out(h) * mask.unsqueeze(-1)


def tensor_fusion(audio: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
    """[H^a; 1] ⊗ [H^l; 1] per frame (eq. 2), flattened: B × T × (A+1)(L+1)."""
    ones = audio.new_ones(*audio.shape[:-1], 1)
    a = torch.cat([audio, ones], dim=-1)
    t = torch.cat([text, ones], dim=-1)
    return (a.unsqueeze(-1) * t.unsqueeze(-2)).flatten(-2)


class JointAudioTextModel(nn.Module):
    """Fan et al. 2022: audio encoder, text encoder, tensor fusion, BiLSTM decoder."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        # Per-band mel statistics of the training data, so that dB inputs reach the convs near unit scale.
        self.register_buffer("mel_mean", torch.zeros(cfg.n_mels))
        self.register_buffer("mel_std", torch.ones(cfg.n_mels))
        self.audio_encoder = AudioEncoder(cfg) if cfg.modalities != "text" else None
        self.text_encoder = TextEncoder(cfg) if cfg.modalities != "audio" else None
        self.decoder = Decoder(cfg)

    def forward(
        self,
        mel: torch.Tensor,
        text: torch.Tensor,
        style: torch.Tensor,
        lengths: torch.Tensor,
        text_present: torch.Tensor,
    ) -> torch.Tensor:
        """All inputs batch-first; ``text_present`` (B, 0 or 1) blanks H^l for requests without words."""
        mask = sequence_mask(lengths, mel.shape[1])
        parts = []
        if self.audio_encoder is not None:
            norm = (mel - self.mel_mean) / self.mel_std
            parts.append(self.audio_encoder(norm, style, mask))
        if self.text_encoder is not None:
            h_text = self.text_encoder(text, mask) * text_present.view(-1, 1, 1)
            parts.append(h_text)
        if self.cfg.modalities == "audio":
            fused = parts[0]
        elif self.cfg.modalities == "text":
            fused = torch.cat([parts[0], style.unsqueeze(1).expand(-1, mel.shape[1], -1)], dim=-1)
        elif self.cfg.fusion == "tensor":
            fused = tensor_fusion(parts[0], parts[1])
        else:
            fused = torch.cat(parts, dim=-1)
        return self.decoder(fused, lengths, mask)

    def set_mel_statistics(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.mel_mean.copy_(mean)
        self.mel_std.copy_(std.clamp_min(1e-3))


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
