"""Training (§4.2.3): Adam at 1e-4, batch 1, MSE of eq. 4, validation each epoch, best checkpoint kept.

Resumable (``checkpoint.pt`` after every epoch holds model, optimiser, RNG states and history), seeded and
deterministic on CPU. Features are computed once per clip and cached, since alignment and the language model
cost far more than a training step.
"""

from __future__ import annotations

import json
import math
import random
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .audio import decode_audio
from .datasets import Dataset, Example, load_datasets, load_target
from .emotion import N_EMOTIONS, EmotionTrack
from .errors import DatasetError
from .features import ClipFeatures, cache_key, extract_features, load_features, save_features
from .inference import BatchInputs, collate
from .model import JointAudioTextModel, count_parameters
from .model_config import ModelConfig
from .modeldir import ModelCard, read_card, save_model_dir, write_card
from .styles import style_vector
from .text_features import PHONES, text_model_info
from .words import BILABIALS

CHECKPOINT_FILE = "checkpoint.pt"


@dataclass
class TrainSettings:
    epochs: int = 100
    lr: float = 1e-4
    batch_size: int = 1
    seed: int = 0
    fps: float = 25.0
    text_model: str = "minilm"
    model: dict = field(default_factory=dict)  # ModelConfig overrides, e.g. {"modalities": "audio"}
    # Modality dropout: the chance, per training sequence, that the text branch is blanked so the same model
    # also serves requests without a transcript. (Older settings files set it in ``model``; still read there.)
    text_dropout: float = 0.3
    val_split: str = "val"  # one split name, or several joined by commas (e.g. "val,val_real")
    patience: int = 0  # stop after this many epochs without a better validation loss (0: never)
    model_id: str = "speechmesh-model"
    max_audio_seconds: float = 120.0
    threads: int = 0  # torch intra-op threads (0: torch's default)
    # Weight of an auxiliary loss on the lip opening (weights-space datasets on the default head), in units of
    # the opening at jawOpen = 1. 0 is the paper's plain MSE. Short bilabial closures barely move the MSE of 52
    # channels, so a model trained on MSE alone smooths them away; the opening is linear in the weights.
    lip_gap_weight: float = 0.0
    # Append each frame's phone shares (text_features.PHONES) to the word vectors: the phones' identity and
    # timing, which 16-frame-smoothed word vectors do not carry (a model needs them to time its own closures).
    phone_features: bool = False
    # Extra weight of the lip-gap loss on the frames of P, B and M: a frame a bilabial covers counts
    # 1 + closure_weight times (by the share it covers), because those 2–3 frames are where lips must meet.
    closure_weight: float = 0.0
    # Weight of an L1 penalty on the predicted lip opening at the frames where a P, B or M phone covers the frame
    # and the target's lips are shut (``contact_frames``). The lip-gap MSE's pull fades as a nearly-shut mouth
    # nears the target, which leaves the network's lips a little apart at many bilabials; L1 pulls as hard all the
    # way to contact. Needs ``lip_gap_weight`` above 0 (it uses the same lip-opening direction).
    contact_weight: float = 0.0
    # Start from this model directory's weights (warm start): layers of the same shape are copied, new
    # text-input columns start at zero, and a new style starts as the mean of the old ones.
    init_from: str | None = None
    # The share of training clips given a sampled emotion (``sample_emotion_frames``): their targets get its
    # expression (teacher/expressions.py, the teacher's own rendering) and the network its emotion input, so the
    # model learns to obey one. 0: a model without the emotion input. Needs ARKit-weight targets.
    emotion_share: float = 0.0
    # Train only what the emotion input adds (its columns of the audio FC and its output layer), every other weight
    # kept as ``init_from`` has it: with no emotion asked for, the model then answers exactly as that model did.
    emotion_only: bool = False

    def __post_init__(self) -> None:
        if "text_dropout" in self.model:  # where settings files before the split put it
            model = dict(self.model)
            self.text_dropout = model.pop("text_dropout")
            self.model = model
        dropout = self.text_dropout
        if isinstance(dropout, bool) or not isinstance(dropout, (int, float)) or not 0 <= dropout < 1:
            raise ValueError(f"text_dropout must be a probability in [0, 1), got {dropout!r}.")
        share = self.emotion_share
        if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 <= share <= 1:
            raise ValueError(f"emotion_share must be a probability in [0, 1], got {share!r}.")
        if self.contact_weight < 0 or self.lip_gap_weight < 0 or self.closure_weight < 0:
            raise ValueError("lip_gap_weight, closure_weight and contact_weight must be 0 or more (a negative weight "
                             "would reward parted lips).")  # fmt: skip
        if self.contact_weight and not self.lip_gap_weight:
            raise ValueError("contact_weight pulls on the lip opening the lip-gap loss measures: give lip_gap_weight "
                             "above 0 too (--lip-gap-weight).")  # fmt: skip

    @classmethod
    def from_file(cls, path: str | Path, **overrides: object) -> TrainSettings:
        data = json.loads(Path(path).read_text())
        data.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**data)


@dataclass
class Prepared:
    """A clip ready for training: its features, its target at the model's frame rate and its style vector."""

    example: Example
    features: ClipFeatures
    target: np.ndarray  # T × D


def prepare(
    dataset: Dataset,
    examples: Sequence[Example],
    settings: TrainSettings,
    cache_dir: Path,
    styles: Sequence[str],
    desc: str = "features",
) -> list[tuple[Prepared, np.ndarray]]:
    """Features and targets for each example, from the cache when they were computed before."""
    out = []
    for ex in tqdm(examples, desc=desc, unit="clip", file=sys.stderr, disable=not examples):
        key = cache_key(
            str(ex.audio_path), ex.audio_path.stat().st_mtime_ns if ex.audio_path.exists() else 0,
            ex.transcript, [w.__dict__ for w in ex.words or []], settings.fps, settings.text_model,
            *(["phones"] if settings.phone_features else []),
        )  # fmt: skip
        path = cache_dir / f"{key}.npz"
        if path.is_file():
            features = load_features(path)
        else:
            if not ex.audio_path.is_file():
                raise DatasetError(f"audio file {ex.audio_path} of example {ex.id!r} is missing")
            audio = decode_audio(ex.audio_path, max_seconds=settings.max_audio_seconds)
            features = extract_features(
                audio,
                fps=settings.fps,
                text=ex.transcript,
                words=ex.words,
                phones=ex.phones,
                text_model=settings.text_model,
                phone_features=settings.phone_features,
            )
            save_features(path, features)
        target = load_target(ex, dataset, settings.fps)
        n = min(features.n_frames, target.shape[0])
        if n < 0.9 * max(features.n_frames, target.shape[0]):
            raise DatasetError(
                f"{ex.target_path} has {target.shape[0]} frames at {settings.fps} fps but its audio "
                f"{ex.audio_path} has {features.n_frames}; the target does not match the audio."
            )
        features = trim(features, n)
        seen = ex.subject in styles
        out.append((Prepared(ex, features, target[:n]), style_vector(styles, ex.subject if seen else None)))
    return out


def trim(f: ClipFeatures, n: int) -> ClipFeatures:
    return f if f.n_frames == n else replace(f, mel=f.mel[:n], text=f.text[:n])


def to_tensors(batch: BatchInputs) -> tuple[torch.Tensor, ...]:
    arrays = (batch.mel, batch.text, batch.style, batch.lengths, batch.text_present)
    return tuple(torch.from_numpy(a) for a in (arrays if batch.emotion is None else (*arrays, batch.emotion)))


def sample_emotion_frames(n_frames: int, fps: float, rng: np.random.Generator) -> np.ndarray:
    """A random emotion input for one training clip (n_frames × 10), covering what callers send: half the clips
    one emotion held throughout, a quarter a mix of two, a quarter a time-coded change between two or three."""

    def mix(k: int) -> np.ndarray:
        vec = np.zeros(N_EMOTIONS)
        vec[rng.choice(N_EMOTIONS, size=k, replace=False)] = rng.uniform(0.25, 1.0, size=k)
        return vec

    draw = rng.random()
    if draw < 0.75:
        return EmotionTrack.constant(mix(1 if draw < 0.5 else 2)).frames(n_frames, fps)
    duration = n_frames / fps
    keys = int(rng.integers(2, 4))
    times = np.sort(rng.uniform(0.0, duration, size=keys))
    values = np.stack([mix(1) if rng.random() < 0.8 else np.zeros(N_EMOTIONS) for _ in range(keys)])
    return EmotionTrack(times, values).frames(n_frames, fps)


def emotion_batch(items: Sequence[Prepared], names: Sequence[str], share: float,
                  rng: np.random.Generator, fps: float) -> tuple[list[np.ndarray], list[Prepared]]:  # fmt: skip
    """Each item's emotion input (zeros: neutral) and its item with the expression added to the target, for the
    ``share`` of items that get a sampled emotion (``TrainSettings.emotion_share``)."""
    from .teacher.expressions import apply_emotion

    emotions, out = [], []
    for p in items:
        n = p.target.shape[0]
        if rng.random() < share:
            frames = sample_emotion_frames(n, fps, rng)
            p = replace(p, target=apply_emotion(p.target, names, frames))
        else:
            frames = np.zeros((n, N_EMOTIONS), np.float32)
        emotions.append(frames)
        out.append(p)
    return emotions, out


def padded_targets(items: Sequence[Prepared]) -> torch.Tensor:
    """B × T × D targets, zero-padded at the end; frames with no ground truth stay NaN (see ``frame_mask``)."""
    t = max(p.target.shape[0] for p in items)
    out = np.zeros((len(items), t, items[0].target.shape[1]), np.float32)
    for i, p in enumerate(items):
        out[i, : p.target.shape[0]] = p.target
    return torch.from_numpy(out)


def frame_mask(target: torch.Tensor, lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B × T mask of the frames a loss counts, the target with NaN rows zeroed): inside each sequence, and
    with ground truth (a tracked face's lost frames are NaN rows and count nowhere)."""
    inside = torch.arange(target.shape[1]).unsqueeze(0) < lengths.unsqueeze(1)
    known = torch.isfinite(target).all(dim=-1)
    return (inside & known).to(target.dtype), torch.nan_to_num(target, nan=0.0)


def masked_mse(pred: torch.Tensor, target: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Eq. 4 averaged over valid frames and output channels (the same minimiser, a scale-free loss)."""
    mask, target = frame_mask(target, lengths)
    mask = mask.unsqueeze(-1)
    return ((pred - target) ** 2 * mask).sum() / (mask.sum().clamp_min(1.0) * pred.shape[-1])


def lip_gap_direction_for(dataset: Dataset) -> torch.Tensor | None:
    """The lip-opening direction in the dataset's weight space, normalised so that jawOpen = 1 opens by 1."""
    if dataset.output_space != "weights" or dataset.template_ref != "default":
        return None
    from .face.default import default_template
    from .lipsync_metrics import lip_gap_direction

    direction = lip_gap_direction(default_template(), dataset.basis_names)
    scale = direction[dataset.basis_names.index("jawOpen")] if "jawOpen" in dataset.basis_names else 0.0
    return torch.from_numpy(direction / (scale or np.abs(direction).max())).float()


def lip_gap_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    lengths: torch.Tensor,
    direction: torch.Tensor,
    frame_weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """MSE of the (floored) lip opening over valid frames; ``frame_weights`` (B × T) weigh some frames more."""
    mask, target = frame_mask(target, lengths)
    gap_pred = torch.relu(pred @ direction)
    gap_target = torch.relu(target @ direction)
    weighted = mask if frame_weights is None else mask * frame_weights
    return (((gap_pred - gap_target) ** 2) * weighted).sum() / mask.sum().clamp_min(1.0)


def bilabial_shares(item: Prepared, fps: float) -> np.ndarray:
    """(T,) the share of each frame of a clip that a P, B or M phone covers."""
    from .text_features import phone_frame_features

    columns = [PHONES.index(p) for p in sorted(BILABIALS)]
    return phone_frame_features(item.features.phones, item.target.shape[0], fps)[:, columns].sum(axis=1)


def contact_frames(item: Prepared, fps: float, direction: torch.Tensor) -> np.ndarray:
    """(T,) float 0/1: frames a P, B or M phone covers, by any share, where the target's lips are shut: opening at
    most ``CLOSED_SHARE`` of the median over the clip's frames with a target. (The metrics take that median over
    speaking frames only; over the whole clip, silences included, the bar is a little lower, so a frame counted
    here is shut by their measure too.) Lost-face frames (NaN targets) are never contact frames. Computed from the
    targets before an emotion is added: ``apply_emotion`` keeps the lip closures."""
    from .lipsync_metrics import CLOSED_SHARE

    target = np.asarray(item.target, dtype=np.float64)
    valid = np.isfinite(target).all(axis=1)
    gap = np.maximum(np.nan_to_num(target) @ direction.double().numpy(), 0.0)
    if not valid.any():
        return np.zeros(len(target), np.float32)
    threshold = CLOSED_SHARE * float(np.median(gap[valid]))
    return ((bilabial_shares(item, fps) > 0) & valid & (gap <= threshold)).astype(np.float32)


def contact_loss(
    pred: torch.Tensor, target: torch.Tensor, lengths: torch.Tensor, direction: torch.Tensor, contact: torch.Tensor
) -> torch.Tensor:
    """The predicted (floored) lip opening at contact frames (``contact``: B × T, 0/1), summed and divided by the
    valid frames as ``lip_gap_loss`` is, so the two weights compare."""
    mask, _ = frame_mask(target, lengths)
    return (torch.relu(pred @ direction) * contact * mask).sum() / mask.sum().clamp_min(1.0)


def padded_rows(rows: Sequence[np.ndarray]) -> torch.Tensor:
    """B × T_max, zero-padded: per-frame values of the clips of a batch."""
    out = np.zeros((len(rows), max(len(r) for r in rows)), np.float32)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return torch.from_numpy(out)


def closure_weights(shares: Sequence[np.ndarray], weight: float) -> torch.Tensor:
    """B × T: 1 + ``weight`` × each frame's bilabial share (``bilabial_shares``; see ``closure_weight``)."""
    return 1.0 + weight * padded_rows(shares)


def warm_start(model: JointAudioTextModel, styles: Sequence[str], model_dir: Path) -> str:
    """Copy a trained model's weights into ``model`` (see ``TrainSettings.init_from``); returns what was done.

    Same-shaped tensors are copied, mel statistics included (the weights expect them). The text input may
    have grown at its end (phone shares added): old columns are copied, new ones start at 0, so the warm model
    begins as the old one. The style columns of the audio FC are matched by name; a new style starts as the
    mean of the old ones; emotion columns (and the emotion output layer) the old model lacks start at 0.
    """
    from safetensors.torch import load_file

    old_card = read_card(model_dir)
    old = load_file(str(model_dir / "model.safetensors"))
    new = model.state_dict()
    copied, widened = 0, []
    for name, tensor in new.items():
        src = old.get(name)
        if src is None:
            continue
        if src.shape == tensor.shape and name != "audio_encoder.fc.weight":
            tensor.copy_(src)
            copied += 1
        elif name == "text_encoder.fc1.weight" and src.shape[0] == tensor.shape[0] and src.shape[1] < tensor.shape[1]:
            tensor.zero_()
            tensor[:, : src.shape[1]] = src
            widened.append(name)
    fc = new.get("audio_encoder.fc.weight")
    if fc is not None and "audio_encoder.fc.weight" in old:
        src, n_old = old["audio_encoder.fc.weight"], len(old_card.styles)
        old_emotions, new_emotions = old_card.config.n_emotions, model.cfg.n_emotions
        channels = src.shape[1] - n_old - old_emotions
        if channels == fc.shape[1] - len(styles) - new_emotions and src.shape[0] == fc.shape[0]:
            fc.zero_()
            fc[:, :channels] = src[:, :channels]
            mean = src[:, channels : channels + n_old].mean(dim=1)
            for j, style in enumerate(styles):
                i = old_card.styles.index(style) if style in old_card.styles else None
                fc[:, channels + j] = src[:, channels + i] if i is not None else mean
            if old_emotions == new_emotions:
                fc[:, channels + len(styles) :] = src[:, channels + n_old :]
            copied += 1
    return f"{copied} tensors copied, {len(widened)} widened ({', '.join(widened) or 'none'})"


def freeze_all_but_emotion(model: JointAudioTextModel) -> None:
    """Leave only the emotion input's weights trainable (``TrainSettings.emotion_only``): the output layer it has
    and its columns of the audio FC (the rest of that tensor gets a zero gradient, so Adam never moves it)."""
    e = model.cfg.n_emotions
    for name, p in model.named_parameters():
        p.requires_grad_(name in ("emotion_out.weight", "audio_encoder.fc.weight"))
    if model.audio_encoder is not None:
        fc = model.audio_encoder.fc.weight
        keep = torch.zeros_like(fc)
        keep[:, fc.shape[1] - e :] = 1.0
        fc.register_hook(lambda grad: grad * keep)


def evaluate_loss(model: JointAudioTextModel, items: Sequence[tuple[Prepared, np.ndarray]],
                  emotion: tuple[Sequence[str], float, int, float] | None = None) -> float:  # fmt: skip
    """Mean MSE over the valid frames of ``items``. ``emotion`` (basis names, share, seed, fps): the same share of
    clips gets a sampled emotion as in training, drawn the same way every epoch, so the score covers the input."""
    model.eval()
    total, frames = 0.0, 0
    rng = np.random.default_rng([emotion[2], 0]) if emotion else None
    with torch.inference_mode():
        for prepared, style in items:
            frames_in = None
            if emotion:
                names, share, _, fps = emotion
                (frames_in,), (prepared,) = emotion_batch([prepared], names, share, rng, fps)
            batch = collate([(prepared.features, style, frames_in)])
            pred = model(*to_tensors(batch))
            known = int(np.isfinite(prepared.target).all(axis=1).sum())
            loss = masked_mse(pred, padded_targets([prepared]), torch.from_numpy(batch.lengths))
            total += float(loss) * known
            frames += known
    return total / max(frames, 1)


def mel_statistics(items: Sequence[tuple[Prepared, np.ndarray]]) -> tuple[torch.Tensor, torch.Tensor]:
    mel = np.concatenate([p.features.mel for p, _ in items])
    return torch.from_numpy(mel.mean(0)), torch.from_numpy(mel.std(0))


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)


def train(
    dataset_spec: str | Sequence[str],
    out_dir: str | Path,
    settings: TrainSettings,
    *,
    cache_dir: str | Path | None = None,
    resume: bool = True,
    log=print,
) -> ModelCard:
    """Train on ``KIND:DIR`` and write a model directory; returns its card."""
    seed_everything(settings.seed)
    if settings.threads:
        torch.set_num_threads(settings.threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dataset = load_datasets(dataset_spec if isinstance(dataset_spec, str) else list(dataset_spec))
    train_examples = dataset.split("train")
    if not train_examples:
        raise DatasetError(f"{dataset_spec} has no examples in the 'train' split")
    val_examples = [e for name in settings.val_split.split(",") for e in dataset.split(name.strip())]
    styles = dataset.subjects("train")
    text_info = text_model_info(settings.text_model)
    phone_dim = len(PHONES) if settings.phone_features else 0
    if settings.emotion_share and not {"jawOpen", "mouthClose"} <= set(dataset.basis_names):
        raise DatasetError(
            f"emotion_share needs ARKit-weight targets (jawOpen, mouthClose, ...); {dataset_spec} has "
            f"{dataset.output_space} targets. Set emotion_share to 0."
        )
    cfg = ModelConfig.from_dict(
        {
            **settings.model,
            "text_dim": text_info.dim + phone_dim,
            "phone_dim": phone_dim,
            "n_styles": len(styles),
            "n_emotions": N_EMOTIONS if settings.emotion_share else 0,
            "output_dim": dataset.output_dim,
        }
    )
    cache = Path(cache_dir) if cache_dir else out / "cache"
    train_items = prepare(dataset, train_examples, settings, cache, styles, desc="train features")
    val_items = prepare(dataset, val_examples, settings, cache, styles, desc="val features")

    model = JointAudioTextModel(cfg)
    model.set_mel_statistics(*mel_statistics(train_items))
    if settings.init_from:
        copied = warm_start(model, styles, Path(settings.init_from))
        log(f"warm start from {settings.init_from}: {copied}")
    if settings.emotion_only:
        if not (settings.init_from and cfg.n_emotions):
            raise DatasetError("emotion_only trains the emotion input of a warm-started model: give init_from "
                               "and an emotion_share above 0.")  # fmt: skip
        freeze_all_but_emotion(model)
    optimiser = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=settings.lr)
    state = {"epoch": 0, "best_val": math.inf, "best_epoch": 0, "history": [], "seconds": 0.0}
    ckpt_path = out / CHECKPOINT_FILE
    if resume and ckpt_path.is_file():
        ckpt = torch.load(ckpt_path, weights_only=False)
        model.load_state_dict(ckpt["model"])
        optimiser.load_state_dict(ckpt["optimiser"])
        state = ckpt["state"]
        torch.set_rng_state(ckpt["torch_rng"])
        log(f"resumed from {ckpt_path} after epoch {state['epoch']}")
    gap_direction = lip_gap_direction_for(dataset) if settings.lip_gap_weight > 0 else None
    if settings.lip_gap_weight > 0 and gap_direction is None:
        raise DatasetError("lip_gap_weight (and contact_weight) need ARKit weights on the default head, which this "
                           "dataset's targets are not: train without them.")  # fmt: skip
    shares = [bilabial_shares(p, settings.fps) for p, _ in train_items] if settings.closure_weight else None
    contacts = (  # contact_weight needs lip_gap_weight (TrainSettings), so gap_direction is set here
        [contact_frames(p, settings.fps, gap_direction) for p, _ in train_items] if settings.contact_weight else None
    )
    rng = np.random.default_rng(settings.seed)
    for _ in range(state["epoch"]):
        rng.permutation(len(train_items))  # replay the shuffles of the epochs already done
        rng.random(len(train_items))
    log(
        f"training {count_parameters(model):,} parameters on {len(train_items)} clips "
        f"({sum(p.target.shape[0] for p, _ in train_items) / settings.fps / 60:.1f} min), "
        f"validating on {len(val_items)}; styles: {', '.join(styles)}"
    )
    card = ModelCard(
        id=settings.model_id,
        config=cfg,
        fps=settings.fps,
        output_space=dataset.output_space,
        basis_names=list(dataset.basis_names),
        template=dataset.template_ref,
        styles=list(styles),
        text_model=settings.text_model,
    )
    if dataset.templates:
        np.savez_compressed(out / "templates.npz", **dataset.templates)

    while state["epoch"] < settings.epochs:
        epoch = state["epoch"] + 1
        started = time.perf_counter()
        model.train()
        order = rng.permutation(len(train_items))
        drop = rng.random(len(train_items)) < settings.text_dropout
        emotion_rng = np.random.default_rng([settings.seed, epoch])  # per epoch, so a resumed run draws the same
        losses = []
        bar = tqdm(range(0, len(order), settings.batch_size), desc=f"epoch {epoch}/{settings.epochs}",
                   unit="batch", file=sys.stderr, leave=False)  # fmt: skip
        for start in bar:
            idx = order[start : start + settings.batch_size]
            items = [train_items[i] for i in idx]
            emotions = [None] * len(items)
            if cfg.n_emotions:
                emotions, prepared = emotion_batch([p for p, _ in items], dataset.basis_names,
                                                   settings.emotion_share, emotion_rng, settings.fps)  # fmt: skip
                items = [(p, s) for p, (_, s) in zip(prepared, items, strict=True)]
            batch = collate([(p.features, s, e) for (p, s), e in zip(items, emotions, strict=True)])
            batch.text_present = batch.text_present * (~drop[idx]).astype(np.float32)
            pred = model(*to_tensors(batch))
            target = padded_targets([p for p, _ in items])
            lengths = torch.from_numpy(batch.lengths)
            loss = masked_mse(pred, target, lengths)
            if gap_direction is not None:
                weights = closure_weights([shares[i] for i in idx], settings.closure_weight) if shares else None
                loss = loss + settings.lip_gap_weight * lip_gap_loss(pred, target, lengths, gap_direction, weights)
            if contacts is not None:
                contact = padded_rows([contacts[i] for i in idx])
                loss = loss + settings.contact_weight * contact_loss(pred, target, lengths, gap_direction, contact)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            losses.append(loss.item())
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.5f}")
        train_loss = float(np.mean(losses))
        val_emotion = (
            (dataset.basis_names, settings.emotion_share, settings.seed, settings.fps) if cfg.n_emotions else None
        )
        val_loss = evaluate_loss(model, val_items, val_emotion) if val_items else train_loss
        state["seconds"] += time.perf_counter() - started
        state["epoch"] = epoch
        state["history"].append({"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss})
        improved = val_loss < state["best_val"]
        if improved:
            state["best_val"], state["best_epoch"] = val_loss, epoch
            card.training = training_summary(dataset_spec, settings, train_items, val_items, state)
            save_model_dir(out, model, card)
        log(f"epoch {epoch}: train {train_loss:.6f}  val {val_loss:.6f}{'  (best)' if improved else ''}")
        torch.save(
            {
                "model": model.state_dict(),
                "optimiser": optimiser.state_dict(),
                "state": state,
                "torch_rng": torch.get_rng_state(),
            },
            ckpt_path.with_suffix(".tmp"),
        )
        ckpt_path.with_suffix(".tmp").replace(ckpt_path)
        if settings.patience and epoch - state["best_epoch"] >= settings.patience:
            log(f"validation loss has not improved for {settings.patience} epochs; stopping")
            break
    card.training = training_summary(dataset_spec, settings, train_items, val_items, state)
    if settings.init_from:  # the lineage: how the weights this run started from were trained
        card.training["init_training"] = read_card(Path(settings.init_from)).training
    best = read_card(out)
    best.training = card.training
    write_card(out, best)
    return best


def training_summary(spec: str, settings: TrainSettings, train_items, val_items, state: dict) -> dict:
    return {
        "dataset": spec,
        "train_clips": len(train_items),
        "val_clips": len(val_items),
        "train_minutes": round(sum(p.target.shape[0] for p, _ in train_items) / settings.fps / 60, 2),
        "epochs": state["epoch"],
        "best_epoch": state["best_epoch"],
        "best_val_loss": state["best_val"],
        "seconds": round(state["seconds"], 1),
        "lr": settings.lr,
        "batch_size": settings.batch_size,
        "text_dropout": settings.text_dropout,
        "lip_gap_weight": settings.lip_gap_weight,
        "phone_features": settings.phone_features,
        "closure_weight": settings.closure_weight,
        "contact_weight": settings.contact_weight,
        "emotion_share": settings.emotion_share,
        "emotion_only": settings.emotion_only,
        "init_from": settings.init_from,
        "seed": settings.seed,
        "history": state["history"],
    }
