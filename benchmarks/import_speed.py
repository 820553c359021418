"""CPU per video frame of ``speechmesh import-video`` (decode, audio, tracking, targets), on one core.

    .venv/bin/python benchmarks/import_speed.py --clips 40 --write docs/benchmarks.md

Imports ``--clips`` GRID clips (every 20th of ../shared/video/grid_s1, so not one speaker's first takes only)
into a temporary folder with the process pinned to one core, and divides the process's CPU time (all its
threads: MediaPipe runs its own) by the frames decoded. Python's and the libraries' start-up are excluded:
the tracker is loaded once on a clip outside the measurement. Target: ≤ 25 ms per 360 × 288 frame.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GRID = ROOT.parent / "shared" / "video" / "grid_s1"


def cpu() -> float:
    u = resource.getrusage(resource.RUSAGE_SELF)
    return u.ru_utime + u.ru_stime


def tracker_only(videos: list[Path]) -> float:
    """CPU ms per frame of MediaPipe alone (``FaceTracker.track`` on frames decoded beforehand)."""
    from speechmesh.video.decode import iter_frames
    from speechmesh.video.tracker import FaceTracker, resolve_model

    clips = [list(iter_frames(v)) for v in videos]
    model = resolve_model()
    c0, n = cpu(), 0
    for frames in clips:
        with FaceTracker(model) as tracker:
            n += tracker.track(frames, 25.0).n_frames
    return 1000 * (cpu() - c0) / n


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clips", type=int, default=40)
    p.add_argument("--json", type=Path)
    p.add_argument("--write", type=Path, help="replace the section in this Markdown file (docs/benchmarks.md)")
    args = p.parse_args(argv)
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

    from speechmesh.video.importer import ImportSettings, import_videos

    videos = sorted((GRID / "video").glob("*.mp4"))[::20][: args.clips]
    with tempfile.TemporaryDirectory() as tmp:
        warm = ImportSettings(out=Path(tmp) / "warm", subject="s1")
        import_videos([videos[-1]], warm, log=lambda m: None)  # loads MediaPipe, the template, scipy
        settings = ImportSettings(out=Path(tmp) / "out", subject="s1", align_dir=GRID / "align")
        c0, t0 = cpu(), time.perf_counter()
        summary = import_videos(videos, settings, log=lambda m: print(m, file=sys.stderr))
        cpu_s, wall_s = cpu() - c0, time.perf_counter() - t0
    frames = summary.frames_tracked + summary.frames_lost
    tracker_ms = tracker_only(videos[:10])
    result = {
        "clips": summary.clips, "frames": frames, "frame_size": "360x288",
        "cpu_ms_per_frame": round(1000 * cpu_s / frames, 2), "wall_ms_per_frame": round(1000 * wall_s / frames, 2),
        "tracker_only_cpu_ms_per_frame": round(tracker_ms, 2),
        "target_ms_per_frame": 25.0, "cores": 1, "machine": f"{os.cpu_count()} CPUs, {platform.processor() or 'x86_64'}",
        "command": "benchmarks/import_speed.py --clips " + str(args.clips) + (" --write docs/benchmarks.md" if args.write else ""),
    }  # fmt: skip
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    if args.write:
        from rest_common import machine, results_note, write_section

        write_section(args.write, "Video import speed", "\n".join([
            "## Video import speed", "",
            f"`speechmesh import-video` on {result['clips']} GRID clips ({result['frames']} frames of 360 × 288), the "
            "process pinned to one core: decoding, audio, MediaPipe Face Landmarker (one thread), head-pose removal "
            f"and the landmark solve. Machine: {machine()}. Command: `{result['command']}`; "
            f"{results_note('import_speed')}.", "",
            "| CPU per frame | wall per frame | of which MediaPipe alone (CPU) | target |",
            "| ---: | ---: | ---: | ---: |",
            f"| {result['cpu_ms_per_frame']:.2f} ms | {result['wall_ms_per_frame']:.2f} ms | "
            f"{result['tracker_only_cpu_ms_per_frame']:.2f} ms | ≤ {result['target_ms_per_frame']:g} ms |", "",
        ]), result, "import_speed")  # fmt: skip
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
