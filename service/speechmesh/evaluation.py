"""Metrics of speech-driven face animation, and the evaluation of a model directory on a dataset split.

Definitions follow CodeTalker (Xing et al. 2023), which the field uses for BIWI and VOCASET:
- LVE: per frame, the maximum over lip vertices of the squared L2 error; averaged over frames.
- FDD: upper-face dynamics deviation: for each upper-face vertex, the standard deviation over time of its
  squared displacement from the template; averaged over vertices; ground truth minus prediction.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .datasets.faceformer import read_index_file
from .errors import DatasetError, TemplateError
from .face.arkit import UPPER_FACE_BLENDSHAPES


def lip_vertex_error(pred: np.ndarray, gt: np.ndarray, lips: np.ndarray) -> float:
    """``pred``/``gt``: T × V × 3 vertices (or offsets); ``lips``: vertex indices."""
    err = ((pred[:, lips] - gt[:, lips]) ** 2).sum(-1)  # T × L squared distances
    return float(err.max(axis=1).mean())


def upper_face_dynamics(offsets: np.ndarray, upper: np.ndarray) -> float:
    """Mean over upper-face vertices of the std over time of the squared displacement."""
    disp = (offsets[:, upper] ** 2).sum(-1)  # T × U
    return float(disp.std(axis=0).mean())


def dynamics_deviation(pred_offsets: np.ndarray, gt_offsets: np.ndarray, upper: np.ndarray) -> float:
    """FDD for one sequence: dynamics of the ground truth minus those of the prediction."""
    return upper_face_dynamics(gt_offsets, upper) - upper_face_dynamics(pred_offsets, upper)


def mean_vertex_error(pred: np.ndarray, gt: np.ndarray) -> float:
    return float(np.linalg.norm(pred - gt, axis=-1).mean())


def weight_errors(pred: np.ndarray, gt: np.ndarray, names: Sequence[str]) -> dict[str, object]:
    """Mean absolute error per blendshape, and averaged over the upper and the lower face."""
    mae = np.abs(pred - gt).mean(axis=0)
    per = {n: float(v) for n, v in zip(names, mae, strict=True)}
    upper = [per[n] for n in names if n in UPPER_FACE_BLENDSHAPES]
    lower = [per[n] for n in names if n not in UPPER_FACE_BLENDSHAPES]
    return {
        "weight_mae": float(mae.mean()),
        "weight_mae_upper": float(np.mean(upper)) if upper else None,
        "weight_mae_lower": float(np.mean(lower)) if lower else None,
        "weight_mae_per_shape": per,
    }


def sequence_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    *,
    output_space: str,
    names: Sequence[str] = (),
    basis: np.ndarray | None = None,
    lips: np.ndarray | None = None,
    upper: np.ndarray | None = None,
) -> dict[str, float]:
    """Metrics of one clip. ``pred``/``gt``: T × D in the model's output space."""
    out: dict[str, float] = {}
    if output_space == "weights":
        out.update({k: v for k, v in weight_errors(pred, gt, names).items() if k != "weight_mae_per_shape"})
        if basis is None:
            return out
        pred_off = np.tensordot(pred, basis, axes=([1], [0]))
        gt_off = np.tensordot(gt, basis, axes=([1], [0]))
    else:
        pred_off = pred.reshape(pred.shape[0], -1, 3)
        gt_off = gt.reshape(gt.shape[0], -1, 3)
    out["mve"] = mean_vertex_error(pred_off, gt_off)
    if lips is not None:
        out["lve"] = lip_vertex_error(pred_off, gt_off, lips)
    if upper is not None:
        out["fdd"] = dynamics_deviation(pred_off, gt_off, upper)
    return out


def evaluate(
    model_dir: str | Path,
    dataset_spec: str | Sequence[str],
    split: str,
    *,
    lips_file: str | Path | None = None,
    upper_file: str | Path | None = None,
    engine: str = "torch",
    cache_dir: str | Path | None = None,
) -> dict[str, object]:
    """Run the model on every clip of ``split`` and average the metrics over clips."""
    from .datasets import load_datasets
    from .inference import Predictor
    from .training import TrainSettings, prepare

    predictor = Predictor(model_dir, engine=engine)  # type: ignore[arg-type]
    card = predictor.card
    dataset = load_datasets(dataset_spec if isinstance(dataset_spec, str) else list(dataset_spec))
    examples = dataset.split(split)
    if not examples:
        raise DatasetError(f"split {split!r} of {dataset_spec} is empty; splits present: {dataset.split_names()}")
    if dataset.output_space != card.output_space or dataset.output_dim != card.config.output_dim:
        raise DatasetError(
            f"model outputs {card.output_space} × {card.config.output_dim} but the dataset holds "
            f"{dataset.output_space} × {dataset.output_dim}"
        )
    lips, upper, basis = regions_for(card, dataset, lips_file, upper_file)
    settings = TrainSettings(fps=card.fps, text_model=card.text_model, phone_features=card.config.phone_dim > 0)
    cache = Path(cache_dir) if cache_dir else Path(model_dir) / "cache"
    items = prepare(dataset, examples, settings, cache, card.styles, desc=f"{split} features")
    per_clip = []
    for prepared, style in items:
        pred = predictor.predict(prepared.features, style)
        if card.output_space == "weights":
            pred = np.clip(pred, 0.0, 1.0)
        known = np.isfinite(prepared.target).all(axis=1)  # frames whose ground truth exists (a tracked face)
        if not known.any():
            continue
        m = sequence_metrics(
            pred[known], prepared.target[known], output_space=card.output_space, names=card.basis_names,
            basis=basis, lips=lips, upper=upper,
        )  # fmt: skip
        per_clip.append({"id": prepared.example.id, **m})
    keys = [k for k in per_clip[0] if k != "id"]
    summary = {k: float(np.mean([c[k] for c in per_clip])) for k in keys}
    return {"model": card.id, "dataset": dataset_spec, "split": split, "clips": len(per_clip), **summary,
            "per_clip": per_clip}  # fmt: skip


def regions_for(card, dataset, lips_file, upper_file) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """Lip and upper-face vertex sets (and the basis, for weight models) for the vertex metrics."""
    n_vertices = dataset.output_dim // 3 if dataset.output_space == "offsets" else 0
    basis = None
    if card.output_space == "weights" and card.template == "default":
        from .face.default import default_template

        template = default_template()
        if list(template.basis_names) != list(card.basis_names):
            raise TemplateError("the default head's blendshapes do not match the model's basis names")
        basis, n_vertices = template.basis, template.n_vertices
    lips = read_index_file(Path(lips_file), n_vertices) if lips_file else dataset.regions.get("lips")
    upper = read_index_file(Path(upper_file), n_vertices) if upper_file else dataset.regions.get("upper_face")
    if basis is not None:
        lips = lips if lips is not None else template.region("lips")
        upper = upper if upper is not None else template.region("upper_face")
    return lips, upper, basis


def write_report(result: dict[str, object], path: str | Path) -> None:
    Path(path).write_text(json.dumps(result, indent=2) + "\n")
