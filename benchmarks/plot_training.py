"""Plot a model directory's training and validation loss per epoch (from model.json's training history), over
every warm-started run it descends from (each run's card keeps the one before as ``init_training``).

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
    runs = card.training_runs()
    fig, ax = plt.subplots(figsize=(7, 4))
    offset = 0
    for i, run in enumerate(runs):
        epochs = [offset + h["epoch"] for h in run["history"]]
        ax.plot(epochs, [h["train_loss"] for h in run["history"]], "o-", color="C0", label="train" if not i else None)
        ax.plot(epochs, [h["val_loss"] for h in run["history"]], "s-", color="C1",
                label="validation (real face val, synthetic val, real val_real)" if not i else None)  # fmt: skip
        if i:
            ax.axvline(offset + 0.5, color="black", alpha=0.4, lw=0.8)
        what = "emotion input only" if run.get("emotion_only") else "all weights"
        ax.annotate(f"from {Path(str(run.get('init_from') or 'scratch')).name}\n({what})", (offset + 0.7, 1.0),
                    xycoords=("data", "axes fraction"), va="top", fontsize=7)  # fmt: skip
        offset = epochs[-1] if epochs else offset
    ax.axvline(offset - len(runs[-1]["history"]) + runs[-1]["best_epoch"], color="grey", ls=":",
               label="kept (best validation)")  # fmt: skip
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (MSE of the 52 ARKit weights; train: + lip terms)", fontsize=8)
    ax.set_yscale("log")
    ax.set_title(f"{card.id}: {card.training['train_minutes']} min of training audio")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3, fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
