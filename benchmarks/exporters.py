"""Size and encode time of every export format for a 10 s clip at 25 fps, against the end-to-end request time.

The clip is real speech (two LibriVox clips from ../shared/speech joined and cut to 10.0 s) animated by the
procedural backend of the pipeline on the default head, so the weights move like speech. The vertex-space rows
use the same motion as bare offsets (weights × basis), as a vertex-space model would return it.

    .venv/bin/python benchmarks/exporters.py                 # print the table
    .venv/bin/python benchmarks/exporters.py --write docs/benchmarks.md

"Request" is the warm end-to-end time of the pipeline (decode, mel, alignment, text model, backend) plus the
encode; "share" is the encode's part of it. Times are medians of ``--repeats`` warm runs.
"""

from __future__ import annotations

import argparse
import io
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from speechmesh.animation import Animation
from speechmesh.exporters import encode
from speechmesh.face.template import Template

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
TITLE = "Exporters"
RESULTS = "exporters"
CLIPS = ("librivox_sense_sensibility_0870.wav", "librivox_sense_sensibility_0880.wav")
SECONDS = 10.0

CASES = [  # (space, format, content, lossless)
    ("weights", "npz", "all", False),
    ("weights", "npy", "offsets", False),
    ("weights", "f32", "offsets", False),
    ("weights", "npy", "weights", False),
    ("weights", "json", "weights", False),
    ("weights", "glb", "weights", False),
    ("weights", "usda", "all", False),
    ("weights", "usdc", "all", False),
    ("weights", "usdz", "all", False),
    ("vertex", "npz", "all", False),
    ("vertex", "glb", "offsets", False),
    ("vertex", "glb", "offsets", True),
    ("vertex", "usda", "offsets", False),
    ("vertex", "usdc", "offsets", False),
    ("vertex", "usdz", "offsets", False),
]


def load_template() -> tuple[Template, str]:
    """The default head (committed asset, else generated in-process), else the ICT FaceKit rig."""
    try:
        from speechmesh.errors import TemplateError
        from speechmesh.face.default import default_template, generate_default_template

        try:
            return default_template(), "default head (assets/default_head.npz)"
        except TemplateError:
            return generate_default_template(), "default head (generated in-process: assets/default_head.npz absent)"
    except ImportError:
        d = np.load(SHARED / "assets" / "ict-facekit" / "face_f16.npz")
        tpl = Template(name="ict-facekit", vertices=d["neutral"].astype(np.float32), faces=d["triangles"],
                       basis=d["deltas"].astype(np.float32), basis_names=[str(n) for n in d["names"]],
                       meters_per_unit=0.01)  # fmt: skip
        return tpl, "ICT FaceKit face (default head not available)"


def speech_clip() -> tuple[bytes, str]:
    import soundfile as sf

    manifest = {}
    for line in (SHARED / "speech" / "manifest.tsv").read_text().splitlines()[1:]:
        cols = line.split("\t")
        manifest[cols[0]] = cols[4]
    parts, rate = [], 16000
    for name in CLIPS:
        audio, rate = sf.read(SHARED / "speech" / name, dtype="float32")
        parts.append(audio if audio.ndim == 1 else audio.mean(axis=1))
    audio = np.concatenate(parts)[: int(SECONDS * rate)]
    buf = io.BytesIO()
    sf.write(buf, audio, rate, format="WAV")
    return buf.getvalue(), " ".join(manifest[n] for n in CLIPS)


def timed(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument(
        "--write",
        type=Path,
        help="replace the '## Exporters' section of this Markdown file and write "
        "its results to docs/results/exporters.json",
    )
    args = ap.parse_args()

    from speechmesh.pipeline import AnimateRequest, Pipeline

    template, template_note = load_template()
    pipeline = Pipeline()
    pipeline.__dict__["template"] = template  # the cached property, set to the template measured here
    wav, text = speech_clip()
    backend = "model" if pipeline.has_model else "procedural"
    request = AnimateRequest(audio=wav, text=text, backend=backend)
    pipeline.run(request)  # warm: loads the text model and the aligner
    anim = pipeline.run(request)
    anim.offsets  # noqa: B018 - weights × basis once, as every exporter of the request would share it
    vertex = Animation(fps=anim.fps, duration=anim.duration, template=template, offsets_=anim.offsets.copy(),
                       words=anim.words, model_id="vertex-space")  # fmt: skip
    spaces = {"weights": anim, "vertex": vertex}
    for a in spaces.values():
        encode(a, "usdc", "offsets")  # warm: loads usd-core's plugins

    # Requests and encodes interleaved, so that both see the same machine load; shares are per repeat.
    request_times: list[float] = []
    encode_times: list[list[float]] = [[] for _ in CASES]
    sizes: list[int] = [0] * len(CASES)
    results: list[object] = [None] * len(CASES)
    for _ in range(args.repeats):
        request_times.append(timed(lambda: pipeline.run(request), 1)[0])
        for i, (space, fmt, content, lossless) in enumerate(CASES):
            seconds, enc = timed(lambda a=spaces[space], f=fmt, c=content, ll=lossless: encode(a, f, c, lossless=ll), 1)
            encode_times[i].append(seconds)
            sizes[i], results[i] = len(enc.data), enc
    request_s = statistics.median(request_times)
    rows = []
    for i, (space, fmt, content, lossless) in enumerate(CASES):
        enc = results[i]
        shares = [e / (r + e) for e, r in zip(encode_times[i], request_times, strict=True)]
        row = {"space": space, "format": fmt + (" lossless" if lossless else ""), "content": content,
               "size_mb": round(sizes[i] / 1e6, 2), "encode_ms": round(statistics.median(encode_times[i]) * 1000),
               "share": round(statistics.median(shares), 2)}  # fmt: skip
        basis = enc.metadata.get("basis")
        if basis:
            row["basis"] = {"method": basis["method"], "components": basis["components"],
                            "relative_error": float(f"{basis['relative_error']:.1e}")}  # fmt: skip
        elif fmt == "glb":
            row["morph_targets"], row["sparse_targets"] = enc.metadata["morph_targets"], enc.metadata["sparse_targets"]
        rows.append(row)
    report = {
        "audio_seconds": SECONDS, "fps": anim.fps, "frames": anim.n_frames, "backend": backend,
        "template": template_note, "vertices": template.n_vertices, "triangles": len(template.faces),
        "blendshapes": 0 if template.basis is None else template.basis.shape[0], "repeats": args.repeats,
        "request_s": round(request_s, 2),
        "stages_ms": {k: round(v * 1000) for k, v in anim.metadata.get("timings", {}).items()},
        "share_budget": 0.2, "machine": f"{os.cpu_count()} cores, {platform.machine()}, load average "
        f"{os.getloadavg()[0]:.1f} at the end", "rows": rows,
    }  # fmt: skip
    table = render(report) + "\n" + NOTES
    print(table)
    if args.write:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from rest_common import write_section

        write_section(args.write, TITLE, table, report, RESULTS)
    return 0


def note(row: dict) -> str:
    basis = row.get("basis")
    if basis:
        return (f"{basis['method']}, K = {basis['components']}, relative error {basis['relative_error']:.1e}"
                if basis["method"] == "pca" else "one target per frame, exact")  # fmt: skip
    if "morph_targets" in row:
        return f"{row['morph_targets']} morph targets, {row['sparse_targets']} of them sparse"
    return ""


def render(r: dict) -> str:
    """The section, from the report that docs/results/exporters.json holds (every number of the table is there)."""
    lines = [
        f"## {TITLE}",
        "",
        f"{r['audio_seconds']:.1f} s of real speech (LibriVox, two clips joined) at {r['fps']:g} fps = {r['frames']} "
        f"frames, {r['backend']} backend, on the {r['template']}: {r['vertices']} vertices, {r['triangles']} "
        f"triangles, {r['blendshapes']} blendshapes. Machine: {r['machine']}. "
        "Command: `.venv/bin/python benchmarks/exporters.py --write docs/benchmarks.md`; "
        f"results: `docs/results/{RESULTS}.json`. "
        f"Warm end-to-end request without encoding: {r['request_s']:.2f} s (median of {r['repeats']}; stages of the "
        "last: " + ", ".join(f"{k} {v} ms" for k, v in r["stages_ms"].items()) + "). "
        f"Share = encode / (request + encode), median over repeats; the budget is {r['share_budget']:.0%}.",
        "",
        "| space | format | content | size | encode | share | notes |",
        "| --- | --- | --- | ---: | ---: | ---: | --- |",
    ]
    for row in r["rows"]:
        flag = "" if row["share"] <= r["share_budget"] else " ⚠"
        lines.append(f"| {row['space']} | {row['format']} | {row['content']} | {row['size_mb']:.2f} MB | "
                     f"{row['encode_ms']} ms | {row['share']:.0%}{flag} | {note(row)} |")  # fmt: skip
    return "\n".join(lines) + "\n"


NOTES = """\
Notes. Weight space (the procedural backend, or a model with a blendshape output) is the main path: json and glb
carry the weights in a few percent of the request, npz/npy/f32 copy the T × V × 3 arrays. glb morph targets are
written as sparse accessors where a shape moves fewer than 6/7 of the vertices, which keeps the default head's 52
shapes to a few MB (dense: 52 × V × 12 bytes). Vertex space glb fits a per-sequence SVD basis (smallest K ≤ 64 within relative error
1e-3); the lossless option stores every frame as its own target instead. USD must write every frame's points
(time samples are the format's portable animation), so its cost grows with T × V: usdc and usdz come close to the
20% budget on the cheap procedural backend, and usda, which prints about 10⁷ floats as text, does not meet it — it
is meant for reading by people; tools should ask for usdc or usdz. npz is stored uncompressed: deflate saves about
a third of the size but costs several times the whole request.
"""


if __name__ == "__main__":
    raise SystemExit(main())
