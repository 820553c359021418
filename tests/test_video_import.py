"""speechmesh import-video end to end on real talking-face clips (GRID s1), its failure modes, frame rates,
and the target solve; the manifest it writes is trained on and evaluated."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from speechmesh.datasets import load_dataset, load_target
from speechmesh.errors import TrackerModelError
from speechmesh.face.default import default_template
from speechmesh.lipsync_metrics import lip_gap
from speechmesh.video import geometry, targets
from speechmesh.video.tracker import BUNDLED_MODEL_SHA256, FaceTracker, Track, resolve_model, sha256_of
from video_support import GRID, grid_clip, read_video, retimed, write_video

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "speechmesh.cli"]
CLIPS = ("bbaf2n", "bbaf3s")


def run_cli(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([*CLI, *args], capture_output=True, text=True, cwd=ROOT, timeout=900,
                          env={**os.environ, "TQDM_DISABLE": "1"})  # fmt: skip
    if check and proc.returncode != 0:
        raise AssertionError(f"{args[0]} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


def summary_of(proc: subprocess.CompletedProcess) -> dict:
    return json.loads(proc.stdout[proc.stdout.index("{") :])


@pytest.fixture(scope="module")
def batch(tmp_path_factory) -> tuple[Path, dict, dict[str, Path]]:
    """Two real clips and three bad files imported in one batch."""
    src = tmp_path_factory.mktemp("videos")
    frames, _, _ = read_video(grid_clip(CLIPS[0]))
    bad = {
        "silent": write_video(src / "silent.mp4", [f for _, f in frames[:25]], Fraction(25)),
        "text": src / "notes.mp4",
        "truncated": src / "cut.mp4",
    }
    bad["text"].write_text("this is a text file, not a video\n")
    data = grid_clip(CLIPS[1]).read_bytes()
    bad["truncated"].write_bytes(data[: len(data) // 3])
    for stem in CLIPS:
        shutil.copy(grid_clip(stem), src / f"{stem}.mp4")
    out = tmp_path_factory.mktemp("imported")
    proc = run_cli("import-video", str(src), "--out", str(out), "--subject", "s1", "--align-dir",
                   str(GRID / "align"), "--split-every", "2")  # fmt: skip
    return out, summary_of(proc), bad


def test_import_writes_a_manifest_of_tracked_clips(batch):
    out, summary, _ = batch
    assert summary["clips"] == 2 and summary["seconds"] == pytest.approx(6.0, abs=0.1)
    assert summary["frames_tracked"] == 150 and summary["frames_lost"] == 0
    dataset = load_dataset(f"manifest:{out}")
    assert dataset.output_space == "weights" and dataset.output_dim == 52 and dataset.template_ref == "default"
    assert sorted(e.split for e in dataset.examples) == ["test", "train"]
    for ex in dataset.examples:
        assert ex.subject == "s1" and ex.target_fps == 25.0
        assert ex.words and ex.transcript == " ".join(w.word for w in ex.words)  # from GRID's .align
        target = load_target(ex, dataset, 25.0)
        assert target.shape == (75, 52) and np.isfinite(target).all() and target.min() >= 0 and target.max() <= 1
        import soundfile as sf

        info = sf.info(str(ex.audio_path))
        assert info.samplerate == 16000 and info.duration == pytest.approx(3.0, abs=0.03)
        track = Track.load(out / "tracks" / f"{ex.id}.npz")
        assert track.landmarks.shape == (75, 478, 3) and track.pose.shape == (75, 4, 4) and track.valid.all()
        assert len(track.blendshape_names) == 52 and track.blendshape_names[0] == "_neutral"
    info = json.loads((out / "dataset.json").read_text())
    assert info["target_method"] == "landmarks" and info["tracker_model_sha256"] == BUNDLED_MODEL_SHA256


def test_targets_open_the_lips_where_the_speaker_does(batch):
    out, _, _ = batch
    dataset = load_dataset(f"manifest:{out}")
    for ex in dataset.examples:
        human = np.load(out / "opening" / f"{ex.id}.npy")
        gap = lip_gap(load_target(ex, dataset, 25.0), default_template())
        assert np.corrcoef(gap, human)[0, 1] > 0.9


def test_bad_files_are_refused_by_name_and_the_rest_imported(batch):
    _, summary, bad = batch
    refused = summary["refused"]
    assert summary["clips_refused"] == 3 and set(refused) == {str(p) for p in bad.values()}
    assert "no audio stream" in refused[str(bad["silent"])]
    for key in ("text", "truncated"):
        assert str(bad[key]) in refused[str(bad[key])]  # the message names the file


def test_import_resumes_without_tracking_again(batch):
    out, _, _ = batch
    track = next((out / "tracks").glob("*.npz"))
    before = track.stat().st_mtime_ns
    proc = run_cli("import-video", *(str(grid_clip(s)) for s in CLIPS), "--out", str(out), "--subject", "s1",
                   "--align-dir", str(GRID / "align"), "--split-every", "2")  # fmt: skip
    assert summary_of(proc)["clips"] == 2 and track.stat().st_mtime_ns == before


def test_train_and_evaluate_read_the_imported_manifest(batch, tmp_path):
    out, _, _ = batch
    model = tmp_path / "model"
    run_cli("train", "--dataset", f"manifest:{out}", "--out", str(model), "--epochs", "1", "--val-split", "test",
            "--phone-features", "--lip-gap-weight", "0.5", "--closure-weight", "10", "--contact-weight", "2")  # fmt: skip
    card = json.loads((model / "model.json").read_text())
    assert card["training"]["contact_weight"] == 2 and card["training"]["lip_gap_weight"] == 0.5  # the default's recipe
    assert card["styles"] == ["s1"] and card["config"]["phone_dim"] == 39 and card["config"]["text_dim"] == 384 + 39
    proc = run_cli("evaluate", "--model", str(model), "--dataset", f"manifest:{out}", "--split", "test")
    report = summary_of(proc)
    assert report["clips"] == 1 and np.isfinite(report["weight_mae"]) and report["lve"] > 0


def test_lost_frames_are_masked_and_counted(tmp_path):
    frames, audio, rate = read_video(grid_clip(CLIPS[0]))
    blank = [np.zeros_like(f) if 30 <= i < 40 else f for i, (_, f) in enumerate(frames)]
    video = write_video(tmp_path / "blank.mp4", blank, Fraction(25), audio, rate)
    out = tmp_path / "out"
    summary = summary_of(run_cli("import-video", str(video), "--out", str(out), "--subject", "s1"))
    assert summary["frames_lost"] == 10 and summary["frames_tracked"] == 65
    dataset = load_dataset(f"manifest:{out}")
    target = load_target(dataset.examples[0], dataset, 25.0)
    lost = np.isnan(target).all(axis=1)
    assert lost[30:40].all() and not lost[:30].any() and not lost[40:].any()
    assert np.isfinite(target[~lost]).all()  # never zeros standing in for a face
    line = json.loads((out / "manifest.jsonl").read_text().splitlines()[0])
    assert line["frames_lost"] == 10


@pytest.mark.parametrize("fps", [Fraction(25), Fraction(30), Fraction(30000, 1001), Fraction(60)])
def test_any_frame_rate_is_resampled_to_the_models(tmp_path, fps):
    frames, audio, rate = read_video(grid_clip(CLIPS[0]))
    video = write_video(tmp_path / f"rate_{float(fps):.2f}.mp4", retimed(frames, float(fps), 3.0), fps, audio, rate)
    out = tmp_path / "out"
    run_cli("import-video", str(video), "--out", str(out), "--subject", "s1")
    dataset = load_dataset(f"manifest:{out}")
    target = load_target(dataset.examples[0], dataset, 25.0)
    assert target.shape[0] == 75 and np.isfinite(target).all()
    reference = geometry.lip_opening(Track.load(next((out / "tracks").glob("*.npz"))).landmarks)
    opening = np.load(next((out / "opening").glob("*.npy")))
    # the 25 fps curve of a retimed video follows the original clip's tracked opening
    original = geometry.lip_opening(FaceTrackerFixture.track(grid_clip(CLIPS[0])).landmarks)
    assert np.corrcoef(opening, original)[0, 1] > 0.9
    assert len(reference) == round(3.0 * float(fps))


class FaceTrackerFixture:
    """One tracking of the original clip, shared by the frame-rate cases."""

    _cache: dict[Path, Track] = {}

    @classmethod
    def track(cls, path: Path) -> Track:
        if path not in cls._cache:
            from speechmesh.video.decode import iter_frames

            with FaceTracker(resolve_model()) as tracker:
                cls._cache[path] = tracker.track(iter_frames(path), 25.0)
        return cls._cache[path]


def test_the_trackers_array_read_matches_mediapipes_public_result():
    """The tracker reads MediaPipe's C result straight into arrays (for speed); it must give exactly what the
    public result objects give, lost frames included, and be the path taken with the installed mediapipe."""
    frames, _, _ = read_video(grid_clip(CLIPS[1]))
    frames = [(t, np.zeros_like(f) if 30 <= i < 36 else f) for i, (t, f) in enumerate(frames[:50])]
    with FaceTracker(resolve_model()) as fast, FaceTracker(resolve_model(), public_result=True) as public:
        assert fast._raw is not None and public._raw is None
        got, want = fast.track(frames, 25.0), public.track(frames, 25.0)
    assert list(got.valid) == list(want.valid) and not got.valid[30:36].any() and got.valid.sum() >= 40
    assert got.blendshape_names == want.blendshape_names and len(got.blendshape_names) == 52
    for name in ("times", "landmarks", "blendshapes", "pose"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)


def test_the_tracker_model_is_checked(tmp_path):
    bundled = resolve_model()
    assert sha256_of(bundled) == BUNDLED_MODEL_SHA256
    wrong = tmp_path / "face_landmarker.task"
    wrong.write_bytes(bundled.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(TrackerModelError, match="SHA-256"):
        resolve_model(wrong, BUNDLED_MODEL_SHA256)
    junk = tmp_path / "junk.task"
    junk.write_text("not a model")
    proc = run_cli("import-video", str(grid_clip(CLIPS[0])), "--out", str(tmp_path / "o"), "--subject", "s1",
                   "--tracker-model", str(junk), check=False)  # fmt: skip
    assert proc.returncode == 2 and str(junk) in proc.stderr


def test_landmark_solve_recovers_known_weights():
    """A real rest face moved by the default head's own basis, at the matched points, solves back to the weights."""
    template = default_template()
    track = FaceTrackerFixture.track(grid_clip(CLIPS[0]))
    aligned = geometry.remove_head_pose(track.landmarks, track.valid)
    rest = geometry.rest_face(aligned, geometry.lip_opening(track.landmarks))
    corr = targets.build_correspondence(rest, template)
    names = template.basis_names
    rng = np.random.default_rng(0)
    speech = ["jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthSmileLeft", "mouthSmileRight",
              "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft", "mouthUpperUpRight",
              "browInnerUp", "eyeBlinkLeft", "eyeBlinkRight"]  # fmt: skip
    truth = np.zeros((40, len(names)))
    for n in speech:
        truth[:, names.index(n)] = rng.uniform(0, 0.8, 40) * (rng.random(40) < 0.5)
    truth[:, names.index("mouthClose")] = np.minimum(
        truth[:, names.index("mouthClose")], truth[:, names.index("jawOpen")]
    )
    moved = np.repeat(rest[None], len(truth), axis=0)
    disp = np.einsum("tk,kvd->tvd", truth, template.basis[:, corr.vertices]) @ corr.rotation  # template → tracked axes
    np.add.at(moved, (slice(None), corr.points), disp / corr.scale)
    solved = targets.landmark_solve(moved, rest, template, corr)
    err = np.abs(solved - truth)[:, [names.index(n) for n in speech]]
    assert err.mean() < 0.03, err.mean(0)
    gap_true, gap_solved = lip_gap(truth, template), lip_gap(solved, template)
    assert np.abs(gap_true - gap_solved).max() < 0.1 * gap_true.max()


def test_targets_solve_onto_a_third_party_avatar(tmp_path):
    """--template AVATAR.glb: the ICT FaceKit rig (53 shapes, its own mesh) gets targets in its own shape order
    whose lip opening follows the speaker's."""
    from speechmesh.face.avatars import load_gltf
    from test_face_avatars import ICT, write_glb

    data = np.load(ICT)
    names = [str(n) for n in data["names"]]
    avatar = tmp_path / "ict.glb"
    write_glb(avatar, data["neutral"].astype(np.float32) * 0.01, data["triangles"].astype(np.int64),
              data["deltas"].astype(np.float32) * 0.01, names)  # fmt: skip
    out = tmp_path / "out"
    run_cli("import-video", str(grid_clip(CLIPS[0])), "--out", str(out), "--subject", "s1", "--template", str(avatar))
    dataset = load_dataset(f"manifest:{out}")
    assert dataset.basis_names == names and dataset.output_dim == len(names)
    target = load_target(dataset.examples[0], dataset, 25.0)
    human = np.load(next((out / "opening").glob("*.npy")))
    gap = lip_gap(target, load_gltf(avatar), names)
    assert np.corrcoef(gap, human)[0, 1] > 0.8


def test_nothing_importable_is_a_clear_error(tmp_path):
    junk = tmp_path / "notes.mp4"
    junk.write_text("not a video")
    proc = run_cli("import-video", str(junk), "--out", str(tmp_path / "o"), "--subject", "s1", check=False)
    assert (
        proc.returncode == 2 and "none of the 1 video(s) could be imported" in proc.stderr and str(junk) in proc.stderr
    )
