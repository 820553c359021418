"""The model stage alone: ms of ONNX Runtime (one thread) per second of audio, the fusion network only.

    .venv/bin/python benchmarks/model_stage.py --write docs/benchmarks.md

Exports the model twice into a temporary folder, the graph before (the tensor fusion's 129 × 65 outer product
formed per frame, then the 8385 → 128 FC) and the served one (``onnx_export.export_onnx``: the FC contracted with
the two factors, ``model.OuterProductLinear``), and times both under ``OnnxRunner`` (the serving runner: one intra-op
thread) on 5 s and 10 s clips at the model's frame rate, batch 1, with torch (one thread) for reference. The cost
does not depend on the values, so the features are random ones of the right shape. Rounds interleave the engines so
that a load change hits all of them alike; each number is the median over the rounds. "CPU" is the calling
thread's CPU time (ONNX Runtime computes in the caller with one thread), which a loaded machine inflates less than
the wall time. A profile of the served graph (ONNX Runtime's own, kernel time per node) says where the time goes,
and the arithmetic the network needs per frame (multiply-adds) says what a core must sustain for the target.
Target (issue 17): ≤ 1.5 ms per audio second.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BUNDLED = ROOT / "service" / "speechmesh" / "models" / "default"
TARGET_MS_PER_AUDIO_S = 1.5
TITLE = "Model stage: the fusion network under ONNX Runtime, one thread"

# Where a node's kernel time counts in the profile, by the first name part that matches (torch's module paths).
PARTS: tuple[tuple[str, str], ...] = (
    ("/decoder/fc_in", "fusion and decoder FC (fc_in)"),
    ("/decoder/lstms", "decoder BiLSTMs"),
    ("/text_encoder", "text encoder (FCs, LSTM)"),
    ("/audio_encoder/convs", "audio convolutions"),
    ("/audio_encoder", "audio FC"),
    ("/decoder/fc_out", "decoder output FC"),
)


def inputs(cfg, frames: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(0)
    return (
        (rng.standard_normal((1, frames, cfg.n_mels)) * 20 - 40).astype(np.float32),
        rng.standard_normal((1, frames, cfg.text_dim)).astype(np.float32),
        np.full((1, cfg.n_styles), 1.0 / cfg.n_styles, np.float32),
        np.array([frames], np.int64),
        np.ones(1, np.float32),
        # a model with the emotion input takes an emotion per frame (its cost does not depend on which)
        *([rng.uniform(0, 1, (1, frames, cfg.n_emotions)).astype(np.float32)] if cfg.n_emotions else []),
    )


def macs_per_frame(cfg) -> dict[str, int]:
    """Multiply-adds per frame of each part of PARTS (the weights' sizes; LSTMs: input and recurrent GEMMs, four
    gates; the fc_in of the tensor fusion as the plain FC over the outer product, which the contraction matches)."""
    lstm = lambda inp, hid: 4 * hid * (inp + hid)  # noqa: E731
    sizes = [cfg.decoder_dim] + [2 * cfg.decoder_lstm_hidden] * (cfg.decoder_lstm_layers - 1)
    text = (
        cfg.text_dim * cfg.text_hidden + cfg.text_hidden * cfg.text_dim_out + lstm(cfg.text_dim_out, cfg.text_dim_out)
    )
    audio_fc = (cfg.n_mels * cfg.conv_channels if cfg.n_mels != cfg.conv_channels else 0) + (
        cfg.conv_channels + cfg.n_styles
    ) * cfg.audio_dim
    return {
        "fusion and decoder FC (fc_in)": cfg.fused_dim * cfg.decoder_dim,
        "decoder BiLSTMs": sum(2 * lstm(s, cfg.decoder_lstm_hidden) for s in sizes),
        "text encoder (FCs, LSTM)": text if cfg.modalities != "audio" else 0,
        "audio convolutions": len(cfg.conv_dilations) * cfg.conv_channels**2 * cfg.conv_kernel
        if cfg.modalities != "text"
        else 0,
        "audio FC": audio_fc if cfg.modalities != "text" else 0,
        "decoder output FC": 2 * cfg.decoder_lstm_hidden * cfg.output_dim,
    }


def fc_in_orders(weight, bias) -> dict:
    """The decoder's first FC on the tensor fusion's factors (B × T × I, B × T × J), in each order tried; weight is
    O × I × J. Torch modules, so that each exports to its own ONNX graph."""
    import torch

    from speechmesh.model import contracted_outer_linear, outer_product

    o, i, j = weight.shape

    class Order(torch.nn.Module):
        def __init__(self, fn) -> None:
            super().__init__()
            self.fn = fn

        def forward(self, a: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return self.fn(a, t)

    def text_first(a: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        u = (t @ weight.reshape(o * i, j).T).unflatten(-1, (o, i))  # B × T × O × I
        return (u @ a.unsqueeze(-1)).squeeze(-1) + bias

    def audio_first_mul_sum(a: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        v = (a @ weight.transpose(0, 1).reshape(i, o * j)).unflatten(-1, (o, j))  # B × T × O × J
        return (v * t.unsqueeze(-2)).sum(-1) + bias

    return {
        "outer product, then GEMM": Order(
            lambda a, t: torch.nn.functional.linear(outer_product(a, t), weight.flatten(1), bias)
        ),
        "audio side first, batched dot (served)": Order(lambda a, t: contracted_outer_linear(a, t, weight, bias)),
        "audio side first, multiply and sum": Order(audio_first_mul_sum),
        "text side first, batched dot": Order(text_first),
    }


def time_orders(model, frames: int, rounds: int, tmp: Path) -> list[dict]:
    """Median thread-CPU ms of the decoder's first FC alone in each order, ONNX Runtime and torch, one thread."""
    import onnxruntime as ort
    import torch

    fc_in = model.decoder.fc_in
    with torch.no_grad():
        weight = fc_in.weight.detach().view(fc_in.out_features, fc_in.left, fc_in.right)  # O × I × J
        orders = fc_in_orders(weight, fc_in.bias.detach())  # constants of each exported graph
        rng = np.random.default_rng(0)
        a = torch.from_numpy(rng.standard_normal((1, frames, fc_in.left)).astype(np.float32))
        t = torch.from_numpy(rng.standard_normal((1, frames, fc_in.right)).astype(np.float32))
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = opts.inter_op_num_threads = 1
        engines = {}
        for k, (name, module) in enumerate(orders.items()):
            path = tmp / f"order{k}.onnx"
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.onnx.export(module, (a, t), str(path), input_names=["a", "t"], opset_version=17, dynamo=False,
                                  dynamic_axes={"a": {0: "batch", 1: "frames"}, "t": {0: "batch", 1: "frames"}})  # fmt: skip
            session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
            engines[("onnx", name)] = lambda a, t, s=session: s.run(None, {"a": a.numpy(), "t": t.numpy()})
            engines[("torch", name)] = module
        timed = time_engines(engines, (a, t), rounds)
    return [{"engine": e, "order": n, "frames": frames, "cpu_ms": round(v["cpu_ms"], 2)} for (e, n), v in timed.items()]


def time_engines(engines: dict, feeds: tuple, rounds: int) -> dict[str, dict[str, float]]:
    """Median wall and thread-CPU ms of each engine over interleaved rounds (after one warm-up call each)."""
    for run in engines.values():
        run(*feeds)
    wall, cpu = defaultdict(list), defaultdict(list)
    for _ in range(rounds):
        for name, run in engines.items():
            w0, c0 = time.perf_counter(), time.thread_time()
            run(*feeds)
            cpu[name].append(1000 * (time.thread_time() - c0))
            wall[name].append(1000 * (time.perf_counter() - w0))
    return {n: {"wall_ms": statistics.median(wall[n]), "cpu_ms": statistics.median(cpu[n])} for n in engines}


def profile(path: Path, feeds: tuple, runs: int) -> dict[str, float]:
    """ONNX Runtime's kernel time per part of the network, ms per call (the mean over ``runs`` calls)."""
    import onnxruntime as ort

    from speechmesh.onnx_export import INPUT_NAMES

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    opts.enable_profiling = True
    with tempfile.TemporaryDirectory() as tmp:
        opts.profile_file_prefix = str(Path(tmp) / "model_stage")
        session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        for _ in range(runs + 1):  # the first call warms up and is left out below
            session.run(None, dict(zip(INPUT_NAMES[: len(feeds)], feeds, strict=True)))
        events = json.loads(Path(session.end_profiling()).read_text())
    kept = defaultdict(float)
    node_events = [e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
    per_call = len(node_events) // (runs + 1)  # every call runs the same nodes; the warm-up's come first
    for e in node_events[per_call:]:
        name = e["name"][: -len("_kernel_time")]
        part = next((label for prefix, label in PARTS if name.startswith(prefix)), "everything else")
        kept[part] += e["dur"] / 1000 / runs
    return dict(sorted(kept.items(), key=lambda kv: -kv[1]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=BUNDLED, help="model directory (default: the bundled model)")
    p.add_argument("--seconds", type=float, nargs="+", default=[5.0, 10.0], help="clip lengths")
    p.add_argument("--rounds", type=int, default=15, help="timed calls per engine and clip")
    p.add_argument("--json", type=Path)
    p.add_argument("--write", type=Path, help="replace the section in this Markdown file (docs/benchmarks.md)")
    args = p.parse_args(argv)

    import onnxruntime as ort
    import torch

    from speechmesh.model import OuterProductLinear
    from speechmesh.modeldir import load_model_dir
    from speechmesh.onnx_export import OnnxRunner, export_model, export_onnx

    torch.set_num_threads(1)
    model, card = load_model_dir(args.model)
    cfg = model.cfg
    with tempfile.TemporaryDirectory() as tmp:
        outer_path = export_model(model, Path(tmp) / "outer.onnx", contract_fusion=False)
        served_path = export_onnx(args.model, Path(tmp) / "served.onnx")

        def torch_run(*feeds: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return model(*(torch.from_numpy(a) for a in feeds)).numpy()

        engines = {
            "onnx_outer_product": OnnxRunner(outer_path, threads=1),
            "onnx_contracted": OnnxRunner(served_path, threads=1),
            "torch": torch_run,
        }
        clips, parity = [], {}
        for seconds in args.seconds:
            frames = round(seconds * card.fps)
            feeds = inputs(cfg, frames)
            ref = torch_run(*feeds)
            for name in ("onnx_outer_product", "onnx_contracted"):
                parity[name] = max(parity.get(name, 0.0), float(np.abs(engines[name](*feeds) - ref).max()))
            timed = time_engines(engines, feeds, args.rounds)
            audio_s = frames / card.fps
            for engine, t in timed.items():
                clips.append({
                    "seconds": audio_s, "frames": frames, "engine": engine,
                    "ms": round(t["wall_ms"], 2), "cpu_ms": round(t["cpu_ms"], 2),
                    "ms_per_audio_s": round(t["wall_ms"] / audio_s, 3),
                    "cpu_ms_per_audio_s": round(t["cpu_ms"] / audio_s, 3),
                })  # fmt: skip
        longest = round(max(args.seconds) * card.fps)
        macs = macs_per_frame(cfg)
        parts = profile(served_path, inputs(cfg, longest), runs=5)
        contracted = isinstance(model.decoder.fc_in, OuterProductLinear)  # only the tensor fusion has orders to try
        orders = time_orders(model, longest, args.rounds, Path(tmp)) if contracted else []

    mflop_per_audio_s = 2 * sum(macs.values()) * card.fps / 1e6
    served = [c for c in clips if c["engine"] == "onnx_contracted"]
    best = min(c["cpu_ms_per_audio_s"] for c in served)
    results = {
        "machine": machine(),
        "command": "benchmarks/model_stage.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "model": card.id,
        "onnxruntime": ort.__version__,
        "torch": torch.__version__,
        "rounds": args.rounds,
        "target_ms_per_audio_s": TARGET_MS_PER_AUDIO_S,
        "clips": clips,
        "max_abs_difference_to_torch": {k: float(f"{v:.2g}") for k, v in parity.items()},
        "profile_ms_per_call": {k: round(v, 2) for k, v in parts.items()},
        "profile_share": {k: round(v / sum(parts.values()), 3) for k, v in parts.items()},
        # each part's multiply-adds × 2 over its kernel time in the profile
        "profile_gflops": {k: round(2 * macs.get(k, 0) * longest / v / 1e6, 1) for k, v in parts.items()},
        "profile_seconds": max(args.seconds),
        "fc_in_orders": orders,
        "macs_per_frame": macs,
        "mflop_per_audio_s": round(mflop_per_audio_s, 1),
        # what one core must sustain to meet the target, and what the served graph sustained here (CPU time)
        "gflops_needed_for_target": round(mflop_per_audio_s / TARGET_MS_PER_AUDIO_S, 1),
        "gflops_achieved": round(mflop_per_audio_s / best, 1),
    }
    print(json.dumps(results, indent=2))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    if args.write:
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from rest_common import results_note, write_section

        write_section(args.write, TITLE, section(results, results_note("model_stage")), results, "model_stage")
    return 0


def machine() -> str:
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    cpu = next(
        (
            ln.split(":", 1)[1].strip()
            for ln in Path("/proc/cpuinfo").read_text().splitlines()
            if ln.startswith("model name")
        ),
        "?",
    )
    return f"{os.cpu_count()} cores ({cpu}), {platform.machine()}, load average {load}"


ENGINE_NAMES = {
    "onnx_outer_product": "ONNX Runtime, outer product formed (the graph before)",
    "onnx_contracted": "ONNX Runtime, contracted (served)",
    "torch": "torch (reference)",
}


def section(r: dict, note: str) -> str:
    rows = "\n".join(
        f"| {c['seconds']:g} s | {ENGINE_NAMES[c['engine']]} | {c['ms_per_audio_s']:.2f} ms | "
        f"{c['cpu_ms_per_audio_s']:.2f} ms | {c['ms']:.1f} ms |"
        for c in r["clips"]
    )
    parts = "\n".join(
        f"| {part} | {ms:.2f} ms | {r['profile_share'][part]:.0%} | {r['profile_gflops'][part] or ''} |"
        for part, ms in r["profile_ms_per_call"].items()
    )
    cpu = {(o["engine"], o["order"]): o["cpu_ms"] for o in r["fc_in_orders"]}
    names = list(dict.fromkeys(o["order"] for o in r["fc_in_orders"]))
    orders = "\n".join(f"| {n} | {cpu['onnx', n]:.2f} ms | {cpu['torch', n]:.2f} ms |" for n in names)
    diff = r["max_abs_difference_to_torch"]
    return f"""## {TITLE}

The network alone (no preprocessing), batch 1, on clips of random features of the right shape, median of {r["rounds"]} interleaved rounds; model `{r["model"]}`, ONNX Runtime {r["onnxruntime"]}, torch {r["torch"]}. "CPU" is the calling thread's CPU time, which a loaded machine inflates less than wall time. The served graph contracts the decoder's first FC with the two factors of the tensor fusion instead of forming their 8385-wide outer product (`model.OuterProductLinear`); both graphs give torch's outputs (largest difference {diff["onnx_outer_product"]:.1e} and {diff["onnx_contracted"]:.1e}). Target: ≤ {r["target_ms_per_audio_s"]} ms per audio second. Machine: {r["machine"]}. Command: `{r["command"]}`; {note}.

| clip | engine | ms per audio s | CPU ms per audio s | ms per clip |
| --- | --- | ---: | ---: | ---: |
{rows}

Where the served graph's time goes on the {r["profile_seconds"]:g} s clip (ONNX Runtime's profile, kernel time per call; GFLOP/s: the part's multiply-adds × 2 over that time):

| part | ms per call | share | GFLOP/s |
| --- | ---: | ---: | ---: |
{parts}

The decoder's first FC alone on the same clip's factors, in each order (CPU ms per call; the FLOPs are the same in every order, only the intermediates differ: the outer product and the audio side first leave about 8400 numbers per frame, the text side first 16512):

| order | ONNX Runtime | torch |
| --- | ---: | ---: |
{orders}

The network needs {r["mflop_per_audio_s"]} MFLOP per audio second (multiply-adds × 2, from the weights' sizes), so the target asks one core for {r["gflops_needed_for_target"]} GFLOP/s sustained; the served graph reached {r["gflops_achieved"]} GFLOP/s here (CPU time). Its two big parts, the fc_in GEMM and the LSTMs, are dense fp32 arithmetic that no reordering shrinks; on an unloaded core of this machine (an AVX2 EPYC of the first Zen generation, two 128-bit FMA units: 16 FLOP per cycle) they ran at about 30 GFLOP/s, near its peak, so the target needs a core with wider vectors (AVX-512) rather than a different graph.

Tried and kept: the contraction (served graph only; torch keeps the outer product, its fastest order, forward and backward, so training is not slowed). Tried and not kept: one bidirectional ONNX LSTM node instead of two one-way ones costs the same as the two (ONNX Runtime runs the directions one after the other on one thread), and the reverse gathers around the backward LSTMs (counted with the BiLSTMs above) take about 1% of the time, too little to be worth a hand-written export of the LSTM with sequence lengths; the export already gives ONNX Runtime's fused LSTM kernel (five LSTM nodes, no loop; `tests/test_model.py` checks it); ONNX Runtime's default graph optimisation is already the highest level (the convolutions arrive fused with their activation); the mel normalisation cannot fold into the first convolution, whose residual adds the normalised input, and costs next to nothing; splitting the contraction's GEMM into 2 to 16 blocks of outputs (to keep its intermediate in cache) gained nothing.
"""


if __name__ == "__main__":
    raise SystemExit(main())
