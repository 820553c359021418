"""The joint audio-text model of Fan et al. 2022 (§3, §4.2.2), one config object and one module.

    mel (T×128) ─ 4 dilated temporal convs (residual, LeakyReLU) ─┬─ concat style, emotion ─ FC 128 ─ H^a
    word vectors (T×D) ─ FC 128 ─ LeakyReLU ─ FC 64 ─ LSTM 64 ──────────────────────────────────── H^l
    H^m = [H^a; 1] ⊗ [H^l; 1]   (129 × 65 = 8385 per frame)
    H^m ─ FC 128 ─ BiLSTM 128 ─ BiLSTM 128 ─ FC out  (vertex offsets 3V, or basis weights K)  ─┬─ + FC(emotion)

The emotion input (a per-frame vector, not in the paper; ``cfg.n_emotions`` > 0) joins the style before the audio
FC, so it can change how the words are articulated, and reaches the output through its own linear layer too,
so its expression does not have to pass through the LSTMs' squashing.

The FC on H^m is linear in each factor, so the exported graph contracts its weight (128 × 129 × 65) with the two
factors instead of forming H^m (``OuterProductLinear``); the weights and their names are those of the plain FC.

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

import torch
from torch import nn
from torch.nn import functional as F

from .model_config import ModelConfig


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
        self.fc = nn.Linear(cfg.conv_channels + cfg.n_styles + cfg.n_emotions, cfg.audio_dim)
        self.n_emotions = cfg.n_emotions

    def forward(self, mel: torch.Tensor, style: torch.Tensor, mask: torch.Tensor,
                emotion: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
        m = mask.unsqueeze(-1)  # B × T × 1
        x = self.input(mel) * m  # B × T × C
        h = x.transpose(1, 2)  # B × C × T: Conv1d's layout
        mc = m.transpose(1, 2)  # B × 1 × T
        for conv in self.convs:
            h = (h + F.leaky_relu(conv(h), self.slope)) * mc  # B × C × T
        h = h.transpose(1, 2)  # B × T × C
        style_frames = style.unsqueeze(1).expand(-1, h.shape[1], -1)  # B × T × S
        if emotion is None and self.n_emotions:  # neutral
            emotion = h.new_zeros(*h.shape[:2], self.n_emotions)
        per_frame = [h, style_frames] if emotion is None else [h, style_frames, emotion]  # emotion: B × T × E
        return self.fc(torch.cat(per_frame, dim=-1)) * m  # B × T × (C+S+E) → B × T × A


class TextEncoder(nn.Module):
    """FC 128, LeakyReLU, FC 64, LSTM 64 over the frame-aligned word vectors (§3.4)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.fc1 = nn.Linear(cfg.text_dim, cfg.text_hidden)
        self.fc2 = nn.Linear(cfg.text_hidden, cfg.text_dim_out)
        self.lstm = nn.LSTM(cfg.text_dim_out, cfg.text_dim_out, batch_first=True)
        self.slope = cfg.leaky_slope

    def forward(self, text: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self.fc2(F.leaky_relu(self.fc1(text), self.slope))  # B × T × D → B × T × text_hidden → B × T × L
        h, _ = self.lstm(h)  # B × T × L; forward in time only: padding at the end cannot reach valid frames
        return h * mask.unsqueeze(-1)  # B × T × L


class BiLSTM(nn.Module):
    """A bidirectional LSTM layer whose backward pass is exact for end-padded batches."""

    def __init__(self, input_size: int, hidden: int) -> None:
        super().__init__()
        self.forward_lstm = nn.LSTM(input_size, hidden, batch_first=True)
        self.backward_lstm = nn.LSTM(input_size, hidden, batch_first=True)

    def forward(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        fwd, _ = self.forward_lstm(x)  # B × T × H
        bwd, _ = self.backward_lstm(reverse_within_length(x, lengths))  # B × T × H, each sequence reversed
        return torch.cat([fwd, reverse_within_length(bwd, lengths)], dim=-1)  # B × T × 2H


def with_one(x: torch.Tensor) -> torch.Tensor:
    """B × T × C → B × T × (C+1): a constant 1 appended to every frame (eq. 2's [H; 1])."""
    return torch.cat([x, x.new_ones(*x.shape[:-1], 1)], dim=-1)


def tensor_fusion(audio: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
    """[H^a; 1] ⊗ [H^l; 1] per frame (eq. 2), flattened: B × T × (A+1)(L+1). The definition, which
    ``OuterProductLinear`` computes the decoder's first layer of without forming it at inference."""
    return outer_product(with_one(audio), with_one(text))


def outer_product(a: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """a ⊗ t per frame, flattened row-major (a's index major): B × T × I, B × T × J → B × T × I·J."""
    return (a.unsqueeze(-1) * t.unsqueeze(-2)).flatten(-2)  # B × T × I × J → B × T × I·J


def contracted_outer_linear(a: torch.Tensor, t: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``F.linear(outer_product(a, t), weight.flatten(1), bias)`` without the B × T × I·J outer product.

    weight is O × I × J (the Linear's O × I·J, row-major over (i, j)): out[o] = Σ_i a[i] Σ_j W[o, i, j] t[j] + b[o].
    The audio side is contracted first, one GEMM (B·T × I) @ (I × O·J), then each frame's O × J block is dotted with
    its t. The FLOPs are those of the outer product's GEMM either way; this order leaves an O·J = 8320-wide
    intermediate (the text side first would leave O·I = 16512) and was the fastest under ONNX Runtime
    (benchmarks/model_stage.py; docs/benchmarks.md)."""
    o, i, j = weight.shape  # plain ints in the export too, so the weight's transpose folds into a constant
    w = weight.transpose(0, 1).reshape(i, o * j)  # I × O·J
    v = (a @ w).unflatten(-1, (o, j))  # B × T × O × J
    return (v @ t.unsqueeze(-1)).squeeze(-1) + bias  # B × T × O × 1 → B × T × O


# The fusions: how H^a (B × T × A, or None without audio), H^l (B × T × L, or None without text) and the style
# (B × S) become the decoder's input: B × T × cfg.fused_dim, or for the tensor fusion the two factors of that
# outer product, which the decoder's OuterProductLinear takes. None has parameters, so the choice adds no state.
Fused = torch.Tensor | tuple[torch.Tensor, torch.Tensor]


class TensorFusion(nn.Module):
    """The paper's outer product of the two branches, each with a constant one appended (eq. 2), handed on as its
    two factors: the decoder's first layer (``OuterProductLinear``) needs the product only through its weights."""

    def forward(self, audio: torch.Tensor, text: torch.Tensor, style: torch.Tensor) -> Fused:
        return with_one(audio), with_one(text)  # B × T × (A+1), B × T × (L+1)


class OuterProductLinear(nn.Linear):
    """``nn.Linear`` over the flattened outer product a ⊗ t of its input pair (B × T × I, B × T × J).

    The weight and bias are those of the ``nn.Linear(I·J, O)`` it stands for (same names, shapes and
    initialisation), so every saved model loads unchanged. Which formula runs is a measured choice per engine
    (benchmarks/model_stage.py): the ONNX export (serving) contracts without the product, which ONNX Runtime runs
    faster; torch forms it, because one big GEMM is what torch runs fastest, in training above all (forward and
    backward). tests/test_model.py checks that the two agree to 1e-5.
    """

    def __init__(self, left: int, right: int, out: int) -> None:
        super().__init__(left * right, out)
        self.left, self.right = left, right  # I and J
        # False exports the outer product instead (the graph before the contraction), for benchmarks/model_stage.py.
        self.contract_in_export = True

    def forward(self, factors: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:  # type: ignore[override]
        a, t = factors  # B × T × I, B × T × J
        if self.contract_in_export and torch.onnx.is_in_onnx_export():
            weight = self.weight.view(self.out_features, self.left, self.right)  # O × I × J
            return contracted_outer_linear(a, t, weight, self.bias)  # B × T × O
        return F.linear(outer_product(a, t), self.weight, self.bias)  # B × T × I·J → B × T × O


class ConcatFusion(nn.Module):
    """Ablation: the two branches side by side."""

    def forward(self, audio: torch.Tensor, text: torch.Tensor, style: torch.Tensor) -> torch.Tensor:
        return torch.cat([audio, text], dim=-1)  # B × T × (A+L)


class AudioOnly(nn.Module):
    """Ablation without the text branch: H^a alone (it already carries the style)."""

    def forward(self, audio: torch.Tensor, text: None, style: torch.Tensor) -> torch.Tensor:
        return audio  # B × T × A


class TextOnly(nn.Module):
    """Ablation without the audio branch: H^l with the style appended to every frame."""

    def forward(self, audio: None, text: torch.Tensor, style: torch.Tensor) -> torch.Tensor:
        style_frames = style.unsqueeze(1).expand(-1, text.shape[1], -1)  # B × T × S
        return torch.cat([text, style_frames], dim=-1)  # B × T × (L+S)


def make_fusion(cfg: ModelConfig) -> nn.Module:
    """The fusion the config names (validated by ``ModelConfig.__post_init__``)."""
    if cfg.modalities == "audio":
        return AudioOnly()
    if cfg.modalities == "text":
        return TextOnly()
    return TensorFusion() if cfg.fusion == "tensor" else ConcatFusion()


class Decoder(nn.Module):
    """FC 128, two bidirectional LSTMs of 128, FC to the output space (eq. 3)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.modalities == "audio+text" and cfg.fusion == "tensor":
            self.fc_in: nn.Linear = OuterProductLinear(cfg.audio_dim + 1, cfg.text_dim_out + 1, cfg.decoder_dim)
        else:
            self.fc_in = nn.Linear(cfg.fused_dim, cfg.decoder_dim)
        sizes = [cfg.decoder_dim] + [2 * cfg.decoder_lstm_hidden] * (cfg.decoder_lstm_layers - 1)
        self.lstms = nn.ModuleList(BiLSTM(s, cfg.decoder_lstm_hidden) for s in sizes)
        self.fc_out = nn.Linear(2 * cfg.decoder_lstm_hidden, cfg.output_dim)

    def forward(self, fused: Fused, lengths: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self.fc_in(fused)  # B × T × F (for the tensor fusion, its two factors) → B × T × decoder_dim
        for lstm in self.lstms:
            h = lstm(h, lengths)  # B × T × 2·decoder_lstm_hidden
        return self.fc_out(h) * mask.unsqueeze(-1)  # B × T × O


class JointAudioTextModel(nn.Module):
    """Fan et al. 2022: audio encoder, text encoder, tensor fusion, BiLSTM decoder.

    Shapes: B sequences, T frames (padded at the end), M mel bands, D text features, S styles, A = audio_dim,
    L = text_dim_out, F = cfg.fused_dim, O = output_dim.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        # Per-band mel statistics of the training data, so that dB inputs reach the convs near unit scale.
        self.register_buffer("mel_mean", torch.zeros(cfg.n_mels))
        self.register_buffer("mel_std", torch.ones(cfg.n_mels))
        self.audio_encoder = AudioEncoder(cfg) if cfg.modalities != "text" else None
        self.text_encoder = TextEncoder(cfg) if cfg.modalities != "audio" else None
        self.fusion = make_fusion(cfg)
        self.decoder = Decoder(cfg)
        # Starts at zero, so that a model warm-started from one without emotions begins as that model.
        self.emotion_out = nn.Linear(cfg.n_emotions, cfg.output_dim, bias=False) if cfg.n_emotions else None
        if self.emotion_out is not None:
            nn.init.zeros_(self.emotion_out.weight)

    def forward(
        self,
        mel: torch.Tensor,  # B × T × M, dB
        text: torch.Tensor,  # B × T × D
        style: torch.Tensor,  # B × S, a one-hot or a convex mix
        lengths: torch.Tensor,  # B, int64: each sequence's frames
        text_present: torch.Tensor,  # B, 0 or 1
        emotion: torch.Tensor | None = None,  # B × T × E, 0–1 (cfg.n_emotions > 0; None: neutral)
    ) -> torch.Tensor:
        """All inputs batch-first; ``text_present`` (B, 0 or 1) blanks H^l for requests without words."""
        mask = sequence_mask(lengths, mel.shape[1])  # B × T, 1 inside each sequence
        if self.emotion_out is not None and emotion is None:
            emotion = mel.new_zeros(*mel.shape[:2], self.emotion_out.in_features)
        elif self.emotion_out is None:
            emotion = None  # a model without the input ignores one
        h_audio = h_text = None
        if self.audio_encoder is not None:
            norm = (mel - self.mel_mean) / self.mel_std  # B × T × M
            h_audio = self.audio_encoder(norm, style, mask, emotion)  # B × T × A
        if self.text_encoder is not None:
            h_text = self.text_encoder(text, mask) * text_present.view(-1, 1, 1)  # B × T × L
        fused = self.fusion(h_audio, h_text, style)  # B × T × F, or the tensor fusion's two factors
        out = self.decoder(fused, lengths, mask)  # B × T × O
        if self.emotion_out is not None:
            out = out + self.emotion_out(emotion) * mask.unsqueeze(-1)  # B × T × E → B × T × O
        return out

    def set_mel_statistics(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.mel_mean.copy_(mean)
        self.mel_std.copy_(std.clamp_min(1e-3))


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
