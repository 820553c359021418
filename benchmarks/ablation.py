"""The paper's Table 3 ablation on the project's corpus, from equal training budgets, plus a synthetic-only model.

    .venv/bin/python benchmarks/ablation.py --synth DATA/synth --real DATA/real --out DATA/ablation \\
        --epochs 6 --json docs/results/ablation.json

Trains (or resumes) one model per variant — audio only, text only, concatenation, tensor fusion — on the
synthetic corpus plus the pseudo-labelled real speech, and a tensor-fusion model on the synthetic corpus only;
every run gets the same epochs, seed, learning rate and batch size. Each is evaluated on Test A (seen styles,
unseen sentences), Test B (voices never seen in training) and the held-out real speakers (val_real): LVE on
the default head and weight MAE against the teacher, upper and lower face.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from speechmesh.evaluation import evaluate
from speechmesh.training import TrainSettings, train

VARIANTS = {
    "audio_only": {"modalities": "audio"},
    "text_only": {"modalities": "text"},
    "concat": {"fusion": "concat"},
    "tensor_fusion": {},
}
KEYS = ("lve", "mve", "fdd", "weight_mae", "weight_mae_upper", "weight_mae_lower")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--synth", type=Path, required=True)
    p.add_argument("--real", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--cache", type=Path)
    p.add_argument("--epochs", type=int, default=6)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--only", action="append", help="run only these variants")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)

    synth, real = f"manifest:{args.synth}", f"manifest:{args.real}"
    runs = {name: ([synth, real], overrides) for name, overrides in VARIANTS.items()}
    runs["synthetic_only"] = ([synth], {})
    cache = args.cache or args.out / "cache"
    results = {}
    for name, (specs, overrides) in runs.items():
        if args.only and name not in args.only:
            continue
        settings = TrainSettings(epochs=args.epochs, model=overrides, threads=args.threads,
                                 val_split="val,val_real" if len(specs) > 1 else "val", model_id=f"ablation-{name}")  # fmt: skip
        card = train(specs, args.out / name, settings, cache_dir=cache, log=lambda m: print(m, file=sys.stderr))
        row = {"epochs": card.training["epochs"], "best_epoch": card.training["best_epoch"],
               "train_seconds": card.training["seconds"], "train_minutes_of_audio": card.training["train_minutes"]}  # fmt: skip
        for split, spec in (("test_a", [synth]), ("test_b", [synth]), ("val_real", [real])):
            r = evaluate(args.out / name, spec, split, cache_dir=cache, engine="onnx")
            row[split] = {k: float(f"{r[k]:.5g}") for k in KEYS if k in r}
        results[name] = row
        print(json.dumps({name: row}), file=sys.stderr)
    report = {"epochs_each": args.epochs, "results": results}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        old = json.loads(args.json.read_text())["results"] if args.json.is_file() else {}
        report["results"] = {**old, **results}
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
