"""Reader for the FaceFormer layout the community uses for BIWI and VOCASET.

Layout (DIR)::

    wav/<subject>_<sentence>.wav
    vertices_npy/<same stem>.npy      T × 3V absolute vertices (T × V × 3 is accepted too)
    templates.pkl                     {subject: V × 3 neutral}, a (Python 2 era) pickle of numpy arrays
    text/<stem>.txt                   optional transcript
    regions/lve.txt, regions/fdd.txt  optional lip / upper-face vertex indices (CodeTalker), exposed as
                                      Dataset.regions["lips"] and ["upper_face"]
    dataset.json                      optional: {"fps": 30, "layout": "biwi"|"vocaset"|"generic", "missing": ...}

Splits follow the naming:

* BIWI (subjects F1..F8, M1..M6, stems ``F2_e01``/``F2_01``): the paper's split. Training subjects F2 F3 F4 M3 M4 M5:
  sentences 1–32 "train", 33–36 "val", 37–40 "test_a". The eight other subjects: sentences 37–40 "test_b"
  (32 sequences, as in Fan et al. 2022 and FaceFormer/CodeTalker), their sentences 1–36 "test_b_extra" so
  nothing is dropped. 25 fps.
* VOCASET (``FaceTalk_170725_00137_TA_sentence01``): FaceFormer's split. The 8 training subjects' sentences 1–40
  "train"; the 2 validation subjects' sentences 21–40 "val" (1–20 "val_extra"); the 2 test subjects' sentences
  21–40 "test_b" (1–20 "test_b_extra"). Stored at 60 fps (FaceFormer subsamples to 30 when it loads).
* Anything else ("generic"): a deterministic 90/10 split, "val" when crc32(stem) % 10 == 0, else "train".
  VOCASET-named subjects outside the 12 known ones fall back to the same rule.

The frame rate comes from ``?fps=`` in the spec, else dataset.json, else the layout (25 / 60), else it is inferred
from frames ÷ audio seconds when that lands within 4 % of a common rate; otherwise loading fails and asks for it.
A wav without its npy is an error unless ``?missing=skip`` (FaceFormer's own loader skips such files).
"""

from __future__ import annotations

import pickle
import re
import statistics
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from .base import Dataset, Example, parse_fps, parse_spec, read_json_object, read_npy_shape

BIWI_TRAIN_SUBJECTS = ("F2", "F3", "F4", "M3", "M4", "M5")
BIWI_TEST_B_SUBJECTS = ("F1", "F5", "F6", "F7", "F8", "M1", "M2", "M6")
VOCASET_TRAIN_SUBJECTS = (
    "FaceTalk_170728_03272_TA", "FaceTalk_170904_00128_TA", "FaceTalk_170725_00137_TA", "FaceTalk_170915_00223_TA",
    "FaceTalk_170811_03274_TA", "FaceTalk_170913_03279_TA", "FaceTalk_170904_03276_TA", "FaceTalk_170912_03278_TA",
)  # fmt: skip
VOCASET_VAL_SUBJECTS = ("FaceTalk_170811_03275_TA", "FaceTalk_170908_03277_TA")
VOCASET_TEST_SUBJECTS = ("FaceTalk_170809_00138_TA", "FaceTalk_170731_00024_TA")
LAYOUT_FPS = {"biwi": 25.0, "vocaset": 60.0}
LAYOUTS = ("biwi", "vocaset", "generic")
# Rates that capture rigs and datasets use; an inferred rate snaps to one of these or is rejected.
COMMON_FPS = (24.0, 25.0, 30.0, 50.0, 60.0, 100.0, 120.0)
REGION_FILES = {"lips": "lve.txt", "upper_face": "fdd.txt"}
OPTIONS = ("fps", "layout", "missing")

_BIWI_SUBJECT = re.compile(r"[FM]\d+")
_BIWI_SENTENCE = re.compile(r"e?(\d+)")
_VOCA_SUBJECT = re.compile(r"FaceTalk_\d+_\d+_TA")
_VOCA_SENTENCE = re.compile(r"sentence(\d+)")
_TRAILING_NUMBER = re.compile(r"(\d+)$")


@dataclass(frozen=True)
class _Item:
    stem: str
    subject: str
    sentence: str  # the stem after "<subject>_"
    wav: Path
    npy: Path
    n_frames: int


def load_faceformer(spec: str) -> Dataset:
    """Read a FaceFormer-layout folder (spec ``"DIR[?fps=..&layout=..&missing=skip]"``); see the module doc."""
    root, options = parse_spec(spec, OPTIONS)
    if not root.is_dir():
        raise DatasetError(f"faceformer dataset folder {root} does not exist.")
    config = {**_read_config(root / "dataset.json"), **options}
    missing = str(config.get("missing", "error"))
    if missing not in ("error", "skip"):
        raise DatasetError(f"option missing={missing!r} for {root}: use 'error' or 'skip'.")

    templates = read_templates_pickle(root / "templates.pkl")
    wav_dir, npy_dir = root / "wav", root / "vertices_npy"
    for folder in (wav_dir, npy_dir):
        if not folder.is_dir():
            raise DatasetError(f"faceformer dataset {root} lacks the folder {folder}.")
    wavs = sorted(p for p in wav_dir.iterdir() if p.suffix.lower() == ".wav" and p.is_file())
    if not wavs:
        raise DatasetError(f"no .wav files in {wav_dir}.")

    items: list[_Item] = []
    dims: dict[int, str] = {}
    for wav in wavs:
        subject = _subject_of(wav.stem, templates)
        if subject not in templates:
            raise DatasetError(
                f"{wav} belongs to subject {subject!r}, which {root / 'templates.pkl'} has no template for; "
                f"add it (known subjects: {', '.join(sorted(templates)) or 'none'})."
            )
        npy = npy_dir / f"{wav.stem}.npy"
        if not npy.is_file():
            if missing == "skip":
                continue
            raise DatasetError(f"{npy} is missing (the vertices for {wav}); add it, or load with ?missing=skip.")
        n_frames, width = _vertex_shape(npy)
        expected = templates[subject].size
        if width != expected:
            raise DatasetError(
                f"{npy} has {width} values per frame but the template of {subject!r} in templates.pkl has "
                f"{expected // 3} vertices ({expected} values); the vertices and template do not match."
            )
        dims.setdefault(width, str(npy))
        items.append(_Item(wav.stem, subject, wav.stem[len(subject) + 1 :], wav, npy, n_frames))
    if not items:
        raise DatasetError(f"none of the wavs in {wav_dir} has vertices in {npy_dir}.")
    if len(dims) > 1:
        raise DatasetError(f"vertex counts differ between sequences ({', '.join(dims.values())}); use one topology.")

    layout = str(config.get("layout") or _detect_layout(items))
    if layout not in LAYOUTS:
        raise DatasetError(f"layout {layout!r} for {root} is unknown; use one of {', '.join(LAYOUTS)}.")
    if "fps" in config:
        fps = parse_fps(config["fps"], f"{root} (spec or dataset.json)")
    elif layout in LAYOUT_FPS:
        fps = LAYOUT_FPS[layout]
    else:
        fps = _infer_fps(items, root)

    examples = [
        Example(
            id=it.stem,
            audio_path=it.wav,
            subject=it.subject,
            split=_split_of(layout, it),
            target_path=it.npy,
            target_fps=fps,
            transcript=_read_transcript(root / "text" / f"{it.stem}.txt"),
        )
        for it in items
    ]
    n_vertices = next(iter(dims)) // 3
    return Dataset(
        kind="faceformer",
        root=root,
        examples=examples,
        output_space="offsets",
        output_dim=n_vertices * 3,
        basis_names=[],
        templates=templates,
        template_ref=None,
        regions=_read_regions(root / "regions", n_vertices),
        absolute_targets=True,
        layout=layout,
    )


def _read_config(path: Path) -> dict:
    config = read_json_object(path, '{"fps": 25}')
    unknown = sorted(set(config) - set(OPTIONS))
    if unknown:
        raise DatasetError(f"{path} has unknown keys {unknown}; allowed: {', '.join(OPTIONS)}.")
    return config


class _ArrayUnpickler(pickle.Unpickler):
    """Unpickles numpy arrays and plain containers only, so a templates.pkl cannot run code."""

    _ALLOWED = {
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy._core.numeric", "_frombuffer"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("_codecs", "encode"),
        ("collections", "OrderedDict"),
        ("builtins", "dict"),
        ("builtins", "list"),
        ("builtins", "tuple"),
    }

    def find_class(self, module: str, name: str):  # noqa: ANN201 - pickle's signature
        # Pickles name numpy's internals numpy.core (numpy 1) or numpy._core (numpy 2); accept both.
        canonical = re.sub(r"^numpy\.core\b", "numpy._core", module)
        canonical = {"__builtin__": "builtins", "copy_reg": "copyreg"}.get(canonical, canonical)
        if (canonical, name) not in self._ALLOWED:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name}")
        if canonical.startswith("numpy._core") and not hasattr(np, "_core"):  # numpy 1.x
            canonical = canonical.replace("numpy._core", "numpy.core", 1)
        return super().find_class(canonical, name)


def read_templates_pickle(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise DatasetError(f"{path} is missing; a faceformer dataset needs the subjects' neutral meshes there.")
    try:
        with path.open("rb") as f:
            raw = _ArrayUnpickler(f, encoding="latin1").load()
    except Exception as exc:  # a corrupt pickle can raise almost anything
        raise DatasetError(f"cannot read {path} as a pickle of numpy arrays ({type(exc).__name__}: {exc}).") from None
    if not isinstance(raw, dict) or not raw:
        raise DatasetError(f"{path} must hold a non-empty dict mapping subject -> V × 3 vertices.")
    templates: dict[str, np.ndarray] = {}
    for key, value in raw.items():
        subject = key.decode("latin1") if isinstance(key, bytes) else str(key)
        arr = np.asarray(value)
        if not np.issubdtype(arr.dtype, np.number) or arr.size == 0 or arr.size % 3:
            raise DatasetError(f"template {subject!r} in {path} has shape {arr.shape}; expected V × 3 numbers.")
        templates[subject] = arr.astype(np.float32).reshape(-1, 3)
    return templates


def _subject_of(stem: str, templates: dict[str, np.ndarray]) -> str:
    """The longest template key that prefixes ``stem`` plus "_"; else the stem up to its last "_" (FaceFormer's)."""
    matches = [s for s in templates if stem.startswith(s + "_")]
    if matches:
        return max(matches, key=len)
    return stem.rsplit("_", 1)[0]


def _vertex_shape(npy: Path) -> tuple[int, int]:
    shape = read_npy_shape(npy)
    if len(shape) == 3 and shape[2] == 3:
        shape = (shape[0], shape[1] * 3)
    if len(shape) != 2 or shape[0] == 0 or shape[1] == 0 or shape[1] % 3:
        raise DatasetError(f"{npy} has shape {shape}; expected T × 3V vertex coordinates with T > 0.")
    return shape[0], shape[1]


def _detect_layout(items: list[_Item]) -> str:
    if all(_BIWI_SUBJECT.fullmatch(i.subject) and _BIWI_SENTENCE.fullmatch(i.sentence) for i in items):
        return "biwi"
    if all(_VOCA_SUBJECT.fullmatch(i.subject) and _VOCA_SENTENCE.fullmatch(i.sentence) for i in items):
        return "vocaset"
    return "generic"


def _sentence_number(sentence: str) -> int | None:
    m = _TRAILING_NUMBER.search(sentence)
    return int(m.group(1)) if m else None


def _hash_split(stem: str) -> str:
    return "val" if zlib.crc32(stem.encode("utf-8")) % 10 == 0 else "train"


def _split_of(layout: str, item: _Item) -> str:
    n = _sentence_number(item.sentence)
    if layout == "biwi" and n is not None:
        if item.subject in BIWI_TRAIN_SUBJECTS:
            if 1 <= n <= 32:
                return "train"
            if 33 <= n <= 36:
                return "val"
            return "test_a" if 37 <= n <= 40 else "extra"
        return "test_b" if 37 <= n <= 40 else "test_b_extra"
    if layout == "vocaset" and n is not None:
        if item.subject in VOCASET_TRAIN_SUBJECTS:
            return "train" if 1 <= n <= 40 else "extra"
        if item.subject in VOCASET_VAL_SUBJECTS:
            return "val" if 21 <= n <= 40 else "val_extra"
        if item.subject in VOCASET_TEST_SUBJECTS:
            return "test_b" if 21 <= n <= 40 else "test_b_extra"
    return _hash_split(item.stem)


def _infer_fps(items: list[_Item], root: Path) -> float:
    import soundfile as sf

    ratios = []
    for it in items[:50]:  # a sample is enough; every sequence of a dataset shares one rate
        try:
            info = sf.info(str(it.wav))
        except (RuntimeError, sf.LibsndfileError) as exc:
            raise DatasetError(f"cannot read {it.wav} as audio ({exc}).") from None
        if info.duration > 0:
            ratios.append(it.n_frames / info.duration)
    if ratios:
        estimate = statistics.median(ratios)
        nearest = min(COMMON_FPS, key=lambda r: abs(r - estimate))
        if abs(nearest - estimate) <= 0.04 * nearest:
            return nearest
    raise DatasetError(
        f"cannot tell the frame rate of {root}: its naming is neither BIWI nor VOCASET and frames per audio second "
        'match no common rate; give it as faceformer:DIR?fps=N or {"fps": N} in dataset.json.'
    )


def _read_transcript(path: Path) -> str | None:
    if not path.is_file():
        return None
    try:
        text = path.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"cannot read transcript {path} as UTF-8 text ({exc}).") from None
    return " ".join(text.split()) or None


def read_index_file(path: Path, n_vertices: int) -> np.ndarray:
    """Vertex indices separated by whitespace and/or commas (CodeTalker's regions/*.txt), checked against V."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"cannot read vertex index file {path} ({exc}).") from None
    tokens = [t for t in re.split(r"[\s,]+", text) if t]
    try:
        idx = np.array([int(t) for t in tokens], dtype=np.int64)
    except ValueError:
        bad = next(t for t in tokens if not re.fullmatch(r"[+-]?\d+", t))
        raise DatasetError(f"vertex index file {path} holds {bad!r}, which is not an integer index.") from None
    if idx.size == 0:
        raise DatasetError(f"vertex index file {path} is empty.")
    if idx.min() < 0 or idx.max() >= n_vertices:
        raise DatasetError(
            f"vertex index file {path} has indices from {idx.min()} to {idx.max()}, outside 0..{n_vertices - 1} "
            "for this mesh."
        )
    return np.unique(idx).astype(np.int32)


def _read_regions(folder: Path, n_vertices: int) -> dict[str, np.ndarray]:
    return {
        region: read_index_file(folder / name, n_vertices)
        for region, name in REGION_FILES.items()
        if (folder / name).is_file()
    }
