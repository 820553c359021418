"""Plot a model directory's training and validation loss per epoch (from model.json's training history).

.venv/bin/python benchmarks/plot_training.py MODEL_DIR [--ablation docs/results/ablation.json] --out docs/images/training_curve.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from speechmesh.modeldir import read_card  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model_dir", type=Path)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    card = read_card(args.model_dir)
    history = card.training["history"]
    epochs = [h["epoch"] for h in history]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(epochs, [h["train_loss"] for h in history], "o-", label="train")
    ax.plot(epochs, [h["val_loss"] for h in history], "s-", label="validation (synthetic val + real val_real)")
    ax.axvline(card.training["best_epoch"], color="grey", ls=":", label="kept (best validation)")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE of the 52 ARKit weights")
    ax.set_yscale("log")
    ax.set_title(f"{card.id}: {card.training['train_minutes']} min of training audio")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
