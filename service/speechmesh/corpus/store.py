"""What the synthetic and the real corpus share: atomic files, per-item records for resuming, and an ordered worker
pool whose results do not depend on scheduling.

Each item leaves three things in the output folder: ``audio/<shard>/<id>.flac``, ``targets/<shard>/<id>.npy`` and
``items/<shard>/<id>.json`` — its record, written last (a shard is a sub-folder: "000", "001" ... for the synthetic
corpus, the source corpus's name for real speech). The record holds the item's ``key`` (a hash of everything
that determines the item), its status ("ok" with the manifest row, or "failed" with a reason). An item counts as
done when its record has the current key and, if ok, its audio and target exist; anything else is redone. The
manifest is rebuilt from the records, in item order, so an interrupted run loses at most the items in flight.

Items are made in blocks of consecutive items, each block in a fresh thread: the aligner keeps per-thread decoders
whose noise statistics carry over from one utterance to the next, so a block is only reproducible when it starts
from fresh decoders. A block is therefore kept or redone as a whole, and its output does not depend on which worker
ran it or what ran before.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import soundfile as sf

from ..audio import SAMPLE_RATE, Audio, frame_count
from ..face.arkit import ARKIT_BLENDSHAPES

AUDIO_DIR, TARGET_DIR, ITEM_DIR = "audio", "targets", "items"
SHARD_SIZE = 1000
# Bump when the content an item key covers changes meaning, so that old items are redone, not reused.
FORMAT_VERSION = 1


@dataclass(frozen=True)
class ItemPaths:
    """Where one item's files live, absolute and relative to the output folder."""

    root: Path
    audio_rel: str
    target_rel: str
    record_rel: str

    @property
    def audio(self) -> Path:
        return self.root / self.audio_rel

    @property
    def target(self) -> Path:
        return self.root / self.target_rel

    @property
    def record(self) -> Path:
        return self.root / self.record_rel


def shard_of(index: int) -> str:
    """The sub-folder of item ``index`` ("000", "001", ...): SHARD_SIZE items a folder keeps listings short."""
    return f"{index // SHARD_SIZE:03d}"


def item_paths(root: Path, item_id: str, shard: str) -> ItemPaths:
    return ItemPaths(
        root=Path(root),
        audio_rel=f"{AUDIO_DIR}/{shard}/{item_id}.flac",
        target_rel=f"{TARGET_DIR}/{shard}/{item_id}.npy",
        record_rel=f"{ITEM_DIR}/{shard}/{item_id}.json",
    )


def item_key(payload: Any) -> str:
    """A stable hash of JSON-serialisable ``payload`` (sorted keys), with the format version."""
    text = json.dumps({"v": FORMAT_VERSION, "item": payload}, sort_keys=True, ensure_ascii=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:20]


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def write_flac(path: Path, samples: np.ndarray) -> None:
    """16 kHz mono 16-bit FLAC, atomically (write then rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    sf.write(tmp, np.clip(samples, -1.0, 1.0), SAMPLE_RATE, subtype="PCM_16", format="FLAC")
    os.replace(tmp, path)


def write_npy(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    with tmp.open("wb") as f:
        np.save(f, array, allow_pickle=False)
    os.replace(tmp, path)


def write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    tmp.write_text(json.dumps(obj, ensure_ascii=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def write_text(path: Path, text: str) -> None:
    """Write a text file atomically; an unchanged file is left alone (keeps its time stamp)."""
    if path.is_file() and path.read_text(encoding="utf-8") == text:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------------- targets and layout

TargetMaker = Callable[..., np.ndarray]  # (audio, words, phones, fps=..., style=...) -> T × 52 weights


def default_target_maker() -> TargetMaker:
    """The teacher rig (imported late, so that workers of a pool import it themselves)."""
    from ..teacher.rig import teacher_weights

    return teacher_weights


def check_targets(targets: object, audio: Audio, fps: float, what: str) -> np.ndarray:
    """The target maker's output as float32, checked to be finite and T × 52 with T = frame_count(duration)."""
    arr = np.asarray(targets, dtype=np.float32)
    expected = (frame_count(audio.duration, fps), len(ARKIT_BLENDSHAPES))
    if arr.shape != expected:
        raise ValueError(f"the target maker gave shape {arr.shape} for {what}, expected {expected} (T × 52 weights)")
    if not np.isfinite(arr).all():
        raise ValueError(f"the target maker gave non-finite weights for {what}")
    return arr


def dataset_info(fps: float, **extra: object) -> dict:
    """dataset.json of a corpus: ARKit weights at ``fps`` on speechmesh's default head, plus ``extra`` keys."""
    return {
        "output_space": "weights",
        "fps": fps,
        "basis_names": list(ARKIT_BLENDSHAPES),
        "template": "default",
        "attribution": "ATTRIBUTION.md",
        **extra,
    }


def worker_count(workers: int | None) -> int:
    """``workers`` as given (at least 1), or min(2, CPUs) for None."""
    if workers is None:
        return max(1, min(2, os.cpu_count() or 1))
    return max(1, int(workers))


def finished_record(paths: ItemPaths, key: str) -> dict | None:
    """The item's record if it is complete for ``key`` (see the module doc), else None."""
    try:
        record = json.loads(paths.record.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or record.get("key") != key:
        return None
    if record.get("status") == "ok":
        return record if paths.audio.is_file() and paths.target.is_file() else None
    return record if record.get("status") == "failed" else None


def remove_item(paths: ItemPaths) -> None:
    for path in (paths.record, paths.audio, paths.target):
        path.unlink(missing_ok=True)


def rounded_times(items: Iterable[Any], digits: int = 4) -> list[dict]:
    """Words or phones as manifest dicts with times rounded (aligners resolve 10 ms; this keeps lines short)."""
    out = []
    for item in items:
        d = dict(item.__dict__) if hasattr(item, "__dict__") else dict(item)
        d["start"], d["end"] = round(float(d["start"]), digits), round(float(d["end"]), digits)
        out.append(d)
    return out


# --------------------------------------------------------------------------------------------- ordered pool


def blocks(items: Iterable[Any], size: int) -> Iterator[list[Any]]:
    """Consecutive runs of ``size`` items (the last may be shorter)."""
    block: list[Any] = []
    for item in items:
        block.append(item)
        if len(block) == size:
            yield block
            block = []
    if block:
        yield block


def in_fresh_thread(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in a new thread, so per-thread state (the aligner keeps its decoders per thread, and they
    carry noise statistics from one utterance to the next) starts fresh: a block of items then comes out the same
    whichever process runs it and whatever ran before."""
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["value"] = fn(*args)
        except BaseException as exc:  # re-raised in the caller's thread
            box["error"] = exc

    thread = threading.Thread(target=target, name="speechmesh-corpus-block")
    thread.start()
    thread.join()
    if "error" in box:
        raise box["error"]
    return box["value"]


_WORKER_STATE: dict[str, Any] = {}


def _init_worker(context: Any) -> None:
    _WORKER_STATE["context"] = context


def _call_worker(fn: Callable[[Any, Any], Any], job: Any) -> Any:
    return fn(job, _WORKER_STATE["context"])


class _Done:
    """A finished result that looks like a Future, for items resolved without a worker."""

    def __init__(self, value: Any) -> None:
        self._value = value

    def result(self) -> Any:
        return self._value

    def cancel(self) -> bool:
        return False


def ordered_results(
    jobs: Iterator[Any],
    fn: Callable[[Any, Any], Any],
    context: Any,
    workers: int,
    ready: Callable[[Any], Any | None] = lambda job: None,
    ahead: Callable[[int], bool] = lambda pending: True,
) -> Iterator[tuple[Any, Any]]:
    """Yield (job, fn(job, context)) in the order of ``jobs``, running ``fn`` in ``workers`` processes.

    ``ready(job)`` may return a result without running ``fn`` (an item already on disk). Jobs are read lazily, at
    most two per worker ahead, and only while ``ahead(number of jobs pending)`` allows (a consumer that knows it
    will soon stop says so); a consumer that stops early closes the generator, and jobs not yet started are
    cancelled. With ``workers <= 1`` everything runs in this process. ``fn`` and ``context``
    must be picklable (module-level functions) when ``workers > 1``; the pool uses "spawn", so no state such as
    open decoders or torch threads is inherited from the caller.
    """
    if workers <= 1:
        for job in jobs:
            done = ready(job)
            yield job, done if done is not None else fn(job, context)
        return
    pending: deque[tuple[Any, Future | _Done]] = deque()
    window = 2 * workers
    executor = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_worker,
        initargs=(context,),
    )
    exhausted = False
    try:
        while True:
            while not exhausted and len(pending) < window and (not pending or ahead(len(pending))):
                job = next(jobs, None)
                if job is None:
                    exhausted = True
                    break
                done = ready(job)
                pending.append((job, _Done(done) if done is not None else executor.submit(_call_worker, fn, job)))
            if not pending:
                return
            job, future = pending.popleft()
            yield job, future.result()
    finally:
        for _, future in pending:
            future.cancel()
        executor.shutdown(wait=True, cancel_futures=True)
