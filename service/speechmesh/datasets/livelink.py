"""Import Live Link Face (iPhone ARKit) captures into a weights-space manifest dataset.

A Live Link Face CSV has a header ``Timecode,BlendShapeCount,EyeBlinkLeft,...,TongueOut,HeadYaw,HeadPitch,...``:
the 52 ARKit weights in PascalCase (in the app's own order, mapped here by name, case-insensitively), then head
and eye rotations, which are not imported. Timecodes read ``HH:MM:SS:FF.fff``: FF is the frame within the second at
the capture rate and .fff a fraction of a frame, so a row's time is HH·3600 + MM·60 + SS + FF.fff / rate.

The rows are put on a uniform grid at the requested rate by linear interpolation in time. Times that wrap past
midnight are unwrapped; a row whose time is not after the previous kept row's (a duplicated timecode) is dropped.
The first row is taken to be the start of the WAV recorded with it (Live Link Face starts both together).
"""

from __future__ import annotations

import csv
import re
import shutil
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..face.arkit import ARKIT_BLENDSHAPES, capitalised
from .base import parse_fps
from .manifest import manifest_path, write_manifest

_TIMECODE = re.compile(r"(\d{1,2}):(\d{2}):(\d{2})[:;.](\d+(?:\.\d*)?)")
# Capture rates the app offers; the timecode's frame field counts up to one of these.
CAPTURE_RATES = (24.0, 25.0, 30.0, 48.0, 50.0, 60.0)
DEFAULT_CAPTURE_FPS = 60.0
DAY_S = 86400.0


def parse_timecode(text: str) -> tuple[float, float]:
    """``"HH:MM:SS:FF.fff"`` -> (whole seconds of the day, frame number with its fraction)."""
    m = _TIMECODE.fullmatch(text.strip())
    if not m:
        raise ValueError(f"timecode {text!r} is not HH:MM:SS:FF(.fff)")
    h, mnt, s = int(m.group(1)), int(m.group(2)), int(m.group(3))
    if mnt >= 60 or s >= 60 or h >= 24:
        raise ValueError(f"timecode {text!r} has minutes, seconds or hours out of range")
    return h * 3600.0 + mnt * 60.0 + s, float(m.group(4))


def read_livelink_csv(csv_path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(seconds of day N, frames N) and N × 52 weights in ARKit order, rows as they appear in the file."""
    path = Path(csv_path)
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            rows = list(csv.reader(f))
    except FileNotFoundError:
        raise DatasetError(f"Live Link CSV {path} does not exist.") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DatasetError(f"cannot read Live Link CSV {path} ({exc}).") from None
    if not rows:
        raise DatasetError(f"Live Link CSV {path} is empty.")
    header = [h.strip().lower() for h in rows[0]]
    col = {h: i for i, h in enumerate(header)}
    missing = (["Timecode"] if "timecode" not in col else []) + [
        capitalised(n) for n in ARKIT_BLENDSHAPES if n.lower() not in col
    ]
    if missing:
        raise DatasetError(
            f"Live Link CSV {path} lacks the columns {', '.join(missing)}; export it from Live Link Face with "
            "all 52 ARKit blendshapes."
        )
    tc_col = col["timecode"]
    weight_cols = [col[n.lower()] for n in ARKIT_BLENDSHAPES]
    seconds, frames, weights = [], [], []
    for lineno, row in enumerate(rows[1:], 2):
        if not any(cell.strip() for cell in row):
            continue
        if len(row) < len(header):
            raise DatasetError(f"{path} line {lineno} has {len(row)} fields but the header has {len(header)}.")
        try:
            sec, frame = parse_timecode(row[tc_col])
        except ValueError as exc:
            raise DatasetError(f"{path} line {lineno}: {exc}.") from None
        try:
            values = [float(row[c]) for c in weight_cols]
        except ValueError:
            bad = next(
                capitalised(n) for n, c in zip(ARKIT_BLENDSHAPES, weight_cols, strict=True) if not _is_float(row[c])
            )
            raise DatasetError(f"{path} line {lineno}: {bad} is not a number.") from None
        if not all(np.isfinite(values)):
            raise DatasetError(f"{path} line {lineno} holds NaN or infinite weights.")
        seconds.append(sec)
        frames.append(frame)
        weights.append(values)
    if not weights:
        raise DatasetError(f"Live Link CSV {path} has a header but no frames.")
    return np.array([seconds, frames], dtype=np.float64), np.array(weights, dtype=np.float64)


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def infer_capture_fps(seconds: np.ndarray, frames: np.ndarray) -> float:
    """The smallest capture rate above every frame number seen, once the take spans a second; else 60."""
    if np.unique(seconds).size < 2:
        return DEFAULT_CAPTURE_FPS
    top = float(np.floor(frames.max()))
    for rate in CAPTURE_RATES:
        if top < rate:
            return rate
    return float(top + 1)


def frame_times(seconds: np.ndarray, frames: np.ndarray, capture_fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Times in seconds from the first row, and the indices of the rows kept (see the module doc)."""
    t = seconds + frames / capture_fps
    # Unwrap midnight: a jump back of more than half a day is the next day, not an out-of-order row.
    wraps = np.concatenate([[0.0], np.cumsum(np.diff(t) < -DAY_S / 2)])
    t = t + wraps * DAY_S
    keep = [0]
    for i in range(1, t.size):
        if t[i] > t[keep[-1]]:
            keep.append(i)
    kept = np.array(keep)
    return t[kept] - t[kept[0]], kept


def livelink_to_weights(
    csv_path: str | Path, fps: float | None = None, capture_fps: float | None = None
) -> tuple[np.ndarray, float]:
    """Read a Live Link Face CSV into (T × 52 float32 ARKit-ordered weights at ``fps``, fps used).

    ``fps`` defaults to the rate the rows come at; ``capture_fps`` is the timecode's frame rate (inferred if None).
    """
    path = Path(csv_path)
    (seconds, frames), weights = read_livelink_csv(path)
    rate = parse_fps(capture_fps, "capture_fps") if capture_fps is not None else infer_capture_fps(seconds, frames)
    if frames.max() >= rate + 1e-6:
        raise DatasetError(
            f"{path}: a timecode has frame {frames.max():g}, not below the timecode rate {rate:g} fps; "
            "pass the take's timecode frame rate as capture_fps."
        )
    t, kept = frame_times(seconds, frames, rate)
    w = weights[kept]
    row_rate = sample_rate(t, rate)
    out_fps = parse_fps(fps, "fps") if fps is not None else row_rate
    duration = t[-1] + 1.0 / row_rate  # the last row covers one sample interval
    n_out = max(1, round(duration * out_fps))
    grid = np.arange(n_out, dtype=np.float64) / out_fps
    on_grid = np.abs(t * out_fps - np.round(t * out_fps)) < 1e-6  # rows at the output's own frame times are
    t = np.where(on_grid, np.round(t * out_fps) / out_fps, t)  # taken as they are, not mixed with a neighbour
    out = np.stack([np.interp(grid, t, w[:, k]) for k in range(w.shape[1])], axis=1)
    return out.astype(np.float32), out_fps


def sample_rate(t: np.ndarray, timecode_fps: float) -> float:
    """Rows per second: the median row spacing snapped to a capture rate within 2 %, else the timecode's rate.

    They differ when the app writes 60 fps samples with a 30 fps timecode (frames 12.0, 12.5, ...).
    """
    if t.size < 2:
        return timecode_fps
    estimate = 1.0 / float(np.median(np.diff(t)))
    nearest = min((*CAPTURE_RATES, timecode_fps), key=lambda r: abs(r - estimate))
    return nearest if abs(nearest - estimate) <= 0.02 * nearest else timecode_fps


def _safe_id(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_.") or "take"


def import_livelink(
    csv_path: str | Path,
    wav_path: str | Path,
    out_dir: str | Path,
    subject: str,
    split: str = "train",
    fps: float | None = None,
    capture_fps: float | None = None,
    example_id: str | None = None,
    text: str | None = None,
) -> Path:
    """Import one Live Link Face take into the manifest dataset at ``out_dir``; returns the manifest's path.

    Writes ``targets/<id>.npy`` (T × 52 ARKit weights at ``fps``, default the rate the rows come at) and copies the WAV to
    ``audio/<id>.wav``, then creates or extends ``manifest.jsonl`` and ``dataset.json`` (weights space, ARKit
    basis, template "default"). The id defaults to ``<subject>_<csv stem>``; importing the same id again replaces
    that example. ``capture_fps`` is the timecode rate, inferred from the frame numbers when not given.
    """
    import soundfile as sf

    csv_path, wav_path, out = Path(csv_path), Path(wav_path), Path(out_dir)
    if not subject or not subject.strip():
        raise DatasetError("import_livelink needs a non-empty subject (the speaking style's name).")
    try:
        sf.info(str(wav_path))
    except (RuntimeError, sf.LibsndfileError) as exc:
        raise DatasetError(f"cannot read {wav_path} as audio ({exc}); pass the WAV recorded with {csv_path}.") from None
    weights, out_fps = livelink_to_weights(csv_path, fps, capture_fps)

    ex_id = _safe_id(example_id or f"{subject}_{csv_path.stem}")
    target = out / "targets" / f"{ex_id}.npy"
    audio = out / "audio" / f"{ex_id}{wav_path.suffix.lower() or '.wav'}"
    target.parent.mkdir(parents=True, exist_ok=True)
    audio.parent.mkdir(parents=True, exist_ok=True)
    np.save(target, weights)
    if audio.resolve() != wav_path.resolve():
        shutil.copyfile(wav_path, audio)  # a copy, not a link, so the dataset folder can be moved or shipped

    entry = {
        "id": ex_id,
        "audio": audio.relative_to(out).as_posix(),
        "text": text,
        "target": target.relative_to(out).as_posix(),
        "subject": subject.strip(),
        "split": split,
        "fps": out_fps,
    }
    info = {"output_space": "weights", "fps": out_fps, "basis_names": list(ARKIT_BLENDSHAPES), "template": "default"}
    return write_manifest(manifest_path(out), [entry], info, append=True)
