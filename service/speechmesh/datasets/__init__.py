"""Datasets for training and evaluation: FaceFormer-layout BIWI/VOCASET folders, JSON-lines manifests, and the
Live Link Face importer. Everything comes back as one ``Dataset`` type; ``load_target`` reads a target at any fps.

The readers are registered here, above the modules they come from: ``base`` holds the shared types and helpers,
each reader builds on it, and nothing below this file needs to know which readers exist.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from ..errors import DatasetError
from .base import Dataset, Example, OutputSpace, load_target, resample_frames
from .faceformer import load_faceformer
from .livelink import import_livelink
from .manifest import load_manifest, write_manifest

# Dataset kinds by the prefix of a spec ("KIND:PATH[?options]"), each with its reader of the rest of the spec.
LOADERS: dict[str, Callable[[str], Dataset]] = {
    "faceformer": load_faceformer,
    "manifest": load_manifest,
}

__all__ = [
    "LOADERS",
    "Dataset",
    "Example",
    "OutputSpace",
    "import_livelink",
    "load_dataset",
    "load_datasets",
    "load_target",
    "resample_frames",
    "write_manifest",
]


def load_dataset(spec: str) -> Dataset:
    """Load a dataset from ``"faceformer:DIR[?fps=30]"`` or ``"manifest:FILE_OR_DIR"``.

    Without a ``KIND:`` prefix the kind is guessed from the folder: a manifest.jsonl (or a .jsonl file) means
    manifest, a wav/ + vertices_npy/ + templates.pkl folder means faceformer.
    """
    kind, sep, rest = spec.partition(":")
    if not sep or kind not in LOADERS:
        kind, rest = _guess_kind(spec), spec
    return LOADERS[kind](rest)


def load_datasets(specs: str | list[str] | tuple[str, ...]) -> Dataset:
    """One dataset from one spec, or the union of several that share an output space and basis.

    Example ids are prefixed with the dataset's index when two datasets use the same id.
    """
    if isinstance(specs, str):
        return load_dataset(specs)
    if not specs:
        raise DatasetError("no dataset given; pass at least one KIND:DIR.")
    parts = [load_dataset(s) for s in specs]
    if len(parts) == 1:
        return parts[0]
    first = parts[0]
    for spec, d in zip(specs[1:], parts[1:], strict=True):
        if (d.output_space, d.output_dim, list(d.basis_names)) != (
            first.output_space,
            first.output_dim,
            list(first.basis_names),
        ):
            raise DatasetError(
                f"{spec} holds {d.output_space} × {d.output_dim} but {specs[0]} holds "
                f"{first.output_space} × {first.output_dim}; datasets trained together must share the output space."
            )
        if d.template_ref != first.template_ref:
            raise DatasetError(f"{spec} is for template {d.template_ref!r} but {specs[0]} for {first.template_ref!r}.")
    seen: set[str] = set()
    examples: list[Example] = []
    for i, d in enumerate(parts):
        for e in d.examples:
            if e.id in seen:
                e = replace(e, id=f"{i}:{e.id}")
            seen.add(e.id)
            examples.append(e)
    templates = {k: v for d in parts for k, v in d.templates.items()}
    regions = first.regions if all(not d.regions for d in parts[1:]) else {}
    return replace(first, kind="+".join(d.kind for d in parts), examples=examples, templates=templates,
                   regions=regions, layout="+".join(d.layout for d in parts))  # fmt: skip


def _guess_kind(spec: str) -> str:
    path = Path(spec.split("?", 1)[0])
    if path.suffix == ".jsonl" or (path / "manifest.jsonl").is_file():
        return "manifest"
    if (path / "templates.pkl").is_file() or (path / "vertices_npy").is_dir():
        return "faceformer"
    raise DatasetError(
        f"cannot tell what kind of dataset {spec!r} is; write it as 'faceformer:DIR' (wav/, vertices_npy/, "
        "templates.pkl) or 'manifest:FILE_OR_DIR' (manifest.jsonl)."
    )
