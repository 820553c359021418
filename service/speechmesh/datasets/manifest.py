"""The manifest dataset: a JSON-lines file of examples plus an optional dataset.json beside it.

manifest.jsonl, one object per line (paths relative to the manifest's folder; absolute paths are kept)::

    {"id": "s1_take3", "audio": "audio/s1_take3.wav", "target": "targets/s1_take3.npy", "subject": "s1",
     "split": "train", "text": "...", "words": [{"word", "start", "end"}...], "phones": [...], "fps": 60}

``id``, ``audio``, ``target``, ``subject`` and ``split`` are required; ``text``, ``words``, ``phones`` and ``fps``
are optional. Other keys are kept by ``write_manifest`` and ignored by the loader.

dataset.json (all keys optional)::

    {"output_space": "weights" | "offsets", "fps": 25, "basis_names": [...], "template": "default",
     "templates": "templates.pkl", "target_kind": "offsets" | "vertices",
     "regions": {"lips": "regions/lve.txt", "upper_face": "regions/fdd.txt"}}

Without ``output_space`` it is inferred from the target width: 52 columns are ARKit weights (names from
``speechmesh.face.arkit``), any other multiple of 3 are vertex offsets. Weights datasets name their rig with
``template`` ("default" = speechmesh's head, or a path). Offsets datasets may ship subjects' neutral meshes in
``templates`` (a FaceFormer-style pickle or an .npz keyed by subject); with ``"target_kind": "vertices"`` the
targets hold absolute vertices and ``load_target`` subtracts them. Each line's ``fps`` overrides the dataset's.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from ..errors import DatasetError, InvalidWordsError
from ..face.arkit import ARKIT_BLENDSHAPES
from ..words import Phone, Word, parse_words, phones_from_json, phones_to_json, words_to_json
from .base import OUTPUT_SPACES, Dataset, Example, parse_fps, parse_spec, read_json_object, read_npy_shape
from .faceformer import read_index_file, read_templates_pickle

MANIFEST_NAME = "manifest.jsonl"
INFO_NAME = "dataset.json"
REQUIRED_KEYS = ("id", "audio", "target", "subject", "split")
LINE_KEYS = ("id", "audio", "text", "words", "phones", "target", "subject", "split", "fps")
TARGET_KINDS = ("offsets", "vertices")


def manifest_path(path: str | Path) -> Path:
    """The manifest file for a spec path: the path itself, or ``manifest.jsonl`` inside a folder."""
    path = Path(path).expanduser()
    if path.is_dir() or (not path.suffix and not path.exists()):
        return path / MANIFEST_NAME
    return path


def load_manifest(spec: str) -> Dataset:
    """Read ``FILE_OR_DIR`` (a manifest.jsonl or its folder) and its dataset.json; see the module doc."""
    path, _ = parse_spec(spec, ())
    file = manifest_path(path)
    if not file.is_file():
        raise DatasetError(f"manifest {file} does not exist.")
    root = file.parent
    info = read_info(root / INFO_NAME)

    examples: list[Example] = []
    seen: dict[str, int] = {}
    width: tuple[int, int] | None = None  # (D, line it was first seen on)
    for lineno, raw in _read_lines(file):
        where = f"{file} line {lineno}"
        example, d = _parse_line(raw, where, root, info)
        if example.id in seen:
            raise DatasetError(
                f"{where}: id {example.id!r} is already used on line {seen[example.id]}; ids must be unique."
            )
        seen[example.id] = lineno
        if width is None:
            width = (d, lineno)
        elif d != width[0]:
            raise DatasetError(
                f"{where}: target {example.target_path} has {d} columns but line {width[1]}'s has {width[0]}; "
                "every target of a dataset has the same width."
            )
        examples.append(example)
    if width is None:
        raise DatasetError(f"manifest {file} has no examples.")
    dim = width[0]

    output_space = info.get("output_space") or _infer_space(dim, file)
    basis_names = _basis_names(info, output_space, dim, root / INFO_NAME)
    templates = _read_templates(info, root) if output_space == "offsets" else {}
    for subject, template in templates.items():
        if template.size != dim:
            raise DatasetError(
                f"template {subject!r} in {root / str(info['templates'])} has {template.size // 3} vertices but the "
                f"targets have {dim} columns ({dim // 3} vertices)."
            )
    absolute = info.get("target_kind", "offsets") == "vertices"
    if absolute:
        if output_space != "offsets":
            raise DatasetError(f'{root / INFO_NAME}: "target_kind": "vertices" needs "output_space": "offsets".')
        lacking = sorted({e.subject for e in examples} - set(templates))
        if lacking:
            raise DatasetError(
                f"{root / INFO_NAME} says targets are absolute vertices, but there is no template for "
                f'{", ".join(lacking)}; add them to "templates".'
            )
    regions = _read_regions(info, root, dim // 3) if output_space == "offsets" else {}
    if output_space == "weights":
        template_ref: str | None = str(info.get("template") or "default")
    else:
        template_ref = str(info["template"]) if info.get("template") else None
    return Dataset(
        kind="manifest",
        root=root,
        examples=examples,
        output_space=output_space,
        output_dim=dim,
        basis_names=basis_names,
        templates=templates,
        template_ref=template_ref,
        regions=regions,
        absolute_targets=absolute,
        layout="manifest",
    )


def read_info(path: Path) -> dict:
    """dataset.json, validated; {} when there is none."""
    if not path.is_file():
        return {}
    return validate_info(read_json_object(path, '{"output_space": "weights", "fps": 25}'), str(path))


def validate_info(info: Mapping, where: str) -> dict:
    info = dict(info)
    space = info.get("output_space")
    if space is not None and space not in OUTPUT_SPACES:
        raise DatasetError(f'{where}: "output_space" must be "weights" or "offsets", got {space!r}.')
    if info.get("fps") is not None:
        info["fps"] = parse_fps(info["fps"], where)
    names = info.get("basis_names")
    if names is not None and (
        not isinstance(names, list) or not all(isinstance(n, str) and n for n in names) or len(set(names)) != len(names)
    ):
        raise DatasetError(f'{where}: "basis_names" must be a list of distinct non-empty strings.')
    kind = info.get("target_kind")
    if kind is not None and kind not in TARGET_KINDS:
        raise DatasetError(f'{where}: "target_kind" must be "offsets" or "vertices", got {kind!r}.')
    regions = info.get("regions")
    if regions is not None and (not isinstance(regions, dict) or not all(isinstance(v, str) for v in regions.values())):
        raise DatasetError(f'{where}: "regions" must map a region name to an index file path.')
    for key in ("template", "templates"):
        if info.get(key) is not None and not isinstance(info[key], str):
            raise DatasetError(f'{where}: "{key}" must be a string (a name or a path).')
    return info


def _read_lines(file: Path) -> Iterable[tuple[int, str]]:
    try:
        with file.open(encoding="utf-8") as f:
            for lineno, line in enumerate(f, 1):
                if line.strip():
                    yield lineno, line
    except UnicodeDecodeError as exc:
        raise DatasetError(f"manifest {file} is not UTF-8 text ({exc}).") from None
    except OSError as exc:
        raise DatasetError(f"cannot read manifest {file} ({exc}).") from None


def _parse_line(raw: str, where: str, root: Path, info: Mapping) -> tuple[Example, int]:
    try:
        obj = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{where} is not valid JSON ({exc.msg} at column {exc.colno}).") from None
    if not isinstance(obj, dict):
        raise DatasetError(f"{where} must be a JSON object with {', '.join(REQUIRED_KEYS)}.")
    missing = [k for k in REQUIRED_KEYS if k not in obj]
    if missing:
        raise DatasetError(f"{where} lacks {', '.join(missing)}; each line needs {', '.join(REQUIRED_KEYS)}.")
    for key in REQUIRED_KEYS:
        if not isinstance(obj[key], str) or not obj[key].strip():
            raise DatasetError(f"{where}: {key!r} must be a non-empty string, got {obj[key]!r:.80}.")
    audio, target = root / obj["audio"], root / obj["target"]
    if not audio.is_file():
        raise DatasetError(f"{where}: audio file {audio} does not exist.")
    if not target.is_file():
        raise DatasetError(f"{where}: target file {target} does not exist.")
    shape = read_npy_shape(target)
    if len(shape) == 3 and shape[2] == 3:
        shape = (shape[0], shape[1] * 3)
    if len(shape) != 2 or shape[0] == 0 or shape[1] == 0:
        raise DatasetError(f"{where}: target file {target} has shape {shape}; expected a non-empty T × D array.")

    if obj.get("fps") is not None:
        fps = parse_fps(obj["fps"], where)
    elif info.get("fps") is not None:
        fps = float(info["fps"])
    else:
        raise DatasetError(f'{where} has no "fps" and dataset.json gives none; add the target frame rate to either.')
    text = obj.get("text")
    if text is not None and not isinstance(text, str):
        raise DatasetError(f"{where}: 'text' must be a string.")
    words = None
    if obj.get("words") is not None:
        try:
            words = parse_words(obj["words"])
        except InvalidWordsError as exc:
            raise DatasetError(f"{where}: {exc.detail}") from None
    phones = None
    if obj.get("phones") is not None:
        phones = _parse_phones(obj["phones"], where)
    example = Example(
        id=obj["id"],
        audio_path=audio,
        subject=obj["subject"],
        split=obj["split"],
        target_path=target,
        target_fps=fps,
        transcript=(" ".join(text.split()) or None) if text is not None else None,
        words=words,
        phones=phones,
    )
    return example, shape[1]


def _parse_phones(value: object, where: str) -> list[Phone]:
    if not isinstance(value, list) or not all(isinstance(p, dict) for p in value):
        raise DatasetError(f"{where}: 'phones' must be a list of {{phone, start, end}} objects.")
    try:
        phones = phones_from_json(value)
    except (KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"{where}: a phone lacks or has a bad phone/start/end ({exc}).") from None
    for i, p in enumerate(phones):
        if not p.phone or not (0 <= p.start < p.end):
            raise DatasetError(f"{where}: phones[{i}] ({p.phone!r}) needs a name and 0 ≤ start < end.")
    return phones


def _infer_space(dim: int, file: Path) -> str:
    if dim == len(ARKIT_BLENDSHAPES):
        return "weights"
    if dim % 3 == 0:
        return "offsets"
    raise DatasetError(
        f"targets of {file} have {dim} columns, neither 52 ARKit weights nor 3 × V offsets; "
        f'state "output_space" and "basis_names" in {file.parent / INFO_NAME}.'
    )


def _basis_names(info: Mapping, space: str, dim: int, where: Path) -> list[str]:
    if space == "offsets":
        if dim % 3:
            raise DatasetError(f"{where}: offsets targets need 3 × V columns, but they have {dim}.")
        return []
    names = info.get("basis_names")
    if names is None:
        if dim != len(ARKIT_BLENDSHAPES):
            raise DatasetError(f'{where}: weights targets have {dim} columns; list their names in "basis_names".')
        return list(ARKIT_BLENDSHAPES)
    if len(names) != dim:
        raise DatasetError(f'{where}: "basis_names" has {len(names)} names but the targets have {dim} columns.')
    return list(names)


def _read_templates(info: Mapping, root: Path) -> dict[str, np.ndarray]:
    ref = info.get("templates")
    if not ref:
        return {}
    path = root / ref
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                return {k: np.asarray(data[k], dtype=np.float32).reshape(-1, 3) for k in data.files}
        except (OSError, ValueError) as exc:
            raise DatasetError(f"cannot read templates {path} as an npz of V × 3 arrays ({exc}).") from None
    return read_templates_pickle(path)


def _read_regions(info: Mapping, root: Path, n_vertices: int) -> dict[str, np.ndarray]:
    return {name: read_index_file(root / rel, n_vertices) for name, rel in (info.get("regions") or {}).items()}


# --- writing -------------------------------------------------------------------------------------------------


def example_to_dict(example: Example, root: Path) -> dict:
    """An Example as a manifest line (paths relative to ``root`` where they lie under it)."""
    out: dict = {"id": example.id, "audio": _rel(example.audio_path, root)}
    if example.transcript is not None:
        out["text"] = example.transcript
    if example.words is not None:
        out["words"] = words_to_json(example.words)
    if example.phones is not None:
        out["phones"] = phones_to_json(example.phones)
    out.update(
        target=_rel(example.target_path, root), subject=example.subject, split=example.split, fps=example.target_fps
    )
    return out


def _rel(path: str | Path, root: Path) -> str:
    path = Path(path)
    if path.is_absolute():
        try:
            return path.resolve().relative_to(root.resolve()).as_posix()
        except ValueError:
            return str(path)  # outside the manifest's folder: keep it absolute
    return path.as_posix()


def _normalize_entry(entry: Example | Mapping, root: Path, index: int) -> dict:
    obj = example_to_dict(entry, root) if isinstance(entry, Example) else dict(entry)
    missing = [k for k in REQUIRED_KEYS if k not in obj]
    if missing:
        raise DatasetError(f"example {index} to write lacks {', '.join(missing)}.")
    for key in ("audio", "target"):
        obj[key] = _rel(obj[key], root)
    for key in ("id", "subject", "split"):
        if not isinstance(obj[key], str) or not obj[key]:
            raise DatasetError(f"example {index} to write: {key!r} must be a non-empty string.")
    if obj.get("words") is not None:
        obj["words"] = [_word_dict(w) for w in obj["words"]]
    if obj.get("phones") is not None:
        obj["phones"] = [phones_to_json([p])[0] if isinstance(p, Phone) else dict(p) for p in obj["phones"]]
    if obj.get("fps") is not None:
        obj["fps"] = parse_fps(obj["fps"], f"example {index} to write")
    ordered = {k: obj[k] for k in LINE_KEYS if obj.get(k) is not None}
    ordered.update({k: v for k, v in obj.items() if k not in LINE_KEYS})
    return ordered


def _word_dict(w: Word | Mapping) -> dict:
    return words_to_json([w])[0] if isinstance(w, Word) else dict(w)


def write_manifest(
    path: str | Path, examples: Iterable[Example | Mapping], dataset_info: Mapping | None = None, append: bool = False
) -> Path:
    """Write ``manifest.jsonl`` (``path`` is the file or its folder) and ``dataset.json`` beside it.

    ``examples`` are manifest-line dicts (or Examples); absolute paths under the manifest's folder are made
    relative. With ``append=True`` an existing manifest is extended: lines with the same id are replaced in place,
    the rest appended, and dataset.json is merged (a different output space or basis is an error; a different fps
    is written onto the new lines instead). Both files are replaced atomically. Returns the manifest's path.
    """
    file = manifest_path(path)
    root = file.parent
    root.mkdir(parents=True, exist_ok=True)
    info = validate_info(dataset_info or {}, "dataset_info")
    new = [_normalize_entry(e, root, i) for i, e in enumerate(examples)]
    ids = [e["id"] for e in new]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise DatasetError(f"examples to write repeat ids {dupes}; ids must be unique.")

    lines: list[dict] = []
    if append and file.is_file():
        old_info = read_info(root / INFO_NAME)
        for key in ("output_space", "basis_names", "target_kind"):
            if key in info and key in old_info and info[key] != old_info[key]:
                raise DatasetError(
                    f"cannot append to {file}: its {key} is {old_info[key]!r} but the new examples have {info[key]!r}."
                )
        if "fps" in info and "fps" in old_info and info["fps"] != old_info["fps"]:
            for e in new:
                e.setdefault("fps", info["fps"])
        info = {**info, **old_info}
        by_id = {e["id"]: e for e in new}
        for lineno, raw in _read_lines(file):
            try:
                obj = json.loads(raw)
            except json.JSONDecodeError as exc:
                raise DatasetError(f"cannot append to {file}: line {lineno} is not valid JSON ({exc.msg}).") from None
            if isinstance(obj, dict) and obj.get("id") in by_id:
                obj = by_id.pop(obj["id"])
            lines.append(obj)
        new = [e for e in new if e["id"] in by_id]
    lines.extend(new)

    _atomic_write(file, "".join(json.dumps(obj, ensure_ascii=False) + "\n" for obj in lines))
    if info:
        _atomic_write(root / INFO_NAME, json.dumps(info, indent=2, ensure_ascii=False) + "\n")
    return file


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
