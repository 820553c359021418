"""The pure parts of real-face import and its metrics: resampling with lost frames, phone shares, lagged r."""

from __future__ import annotations

import numpy as np
import pytest

from speechmesh.lipsync_metrics import bilabial_agreement, lagged_correlation, shut_at_bilabials
from speechmesh.text_features import PHONES, phone_frame_features
from speechmesh.video.geometry import lip_opening, remove_head_pose, resample_to_frames, similarity
from speechmesh.words import Phone


def test_resampling_at_the_same_rate_is_the_identity():
    times = np.arange(10) / 25.0
    values = np.random.default_rng(0).normal(size=(10, 3))
    out, ok = resample_to_frames(times, values, np.ones(10, bool), 25.0, 25.0, 10)
    assert ok.all() and np.allclose(out, values)


@pytest.mark.parametrize("src_fps", [30.0, 30000 / 1001, 60.0])
def test_resampling_follows_a_signal_across_rates(src_fps):
    duration = 2.0
    times = np.arange(round(duration * src_fps)) / src_fps
    signal = lambda t: np.sin(2 * np.pi * 1.3 * t)  # noqa: E731
    values = signal(times + 0.5 / src_fps)[:, None]  # a frame stands for its interval's centre
    out, ok = resample_to_frames(times, values, np.ones(len(times), bool), src_fps, 25.0, 50)
    centres = (np.arange(50) + 0.5) / 25.0
    assert ok.all() and np.abs(out[:, 0] - signal(centres)).max() < 0.02


def test_a_lost_frame_is_never_interpolated_over():
    times = np.arange(60) / 60.0
    valid = np.ones(60, bool)
    valid[20] = False
    values = np.arange(60, dtype=float)[:, None]
    out, ok = resample_to_frames(times, values, valid, 60.0, 25.0, 25)
    centres = (np.arange(25) + 0.5) / 25.0
    blends_20 = np.abs(centres - (20 + 0.5) / 60.0) < 1 / 60.0
    assert not ok[blends_20].any() and ok[~blends_20].all() and np.isnan(out[~ok]).all()


def test_head_pose_is_removed_and_the_opening_is_scale_free():
    rng = np.random.default_rng(1)
    face = rng.normal(size=(478, 3)) * 50
    frames = []
    for k in range(5):
        angle = 0.1 * k
        rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
        frames.append((1 + 0.2 * k) * face @ rot.T + [10 * k, -5 * k, 3 * k])
    frames = np.array(frames)
    aligned = remove_head_pose(frames, np.ones(5, bool))
    assert np.abs(aligned - aligned[0]).max() < 1e-6  # a rigidly moving face is one face
    assert np.allclose(lip_opening(frames), lip_opening(frames[:1]))
    s, r, t = similarity(face, 2 * face + 1)
    assert s == pytest.approx(2) and np.allclose(r, np.eye(3)) and np.allclose(t, 1)


def test_phone_shares_cover_each_frame_in_proportion():
    phones = [Phone("B", 0.10, 0.13), Phone("AH0", 0.13, 0.30), Phone("SIL", 0.3, 0.5)]
    shares = phone_frame_features(phones, 10, 25.0)
    b, ah = PHONES.index("B"), PHONES.index("AH")
    assert shares.shape == (10, len(PHONES))
    assert shares[2, b] == pytest.approx(0.5) and shares[3, b] == pytest.approx(0.25)  # 20 ms of [80, 120) ms
    assert shares[3, ah] == pytest.approx(0.75) and shares[4, ah] == pytest.approx(1.0) and shares[2, ah] == 0
    assert shares[8:].sum() == 0  # silence and unknown labels are zero


def test_lagged_correlation_finds_the_shift():
    rng = np.random.default_rng(2)
    human = np.convolve(rng.normal(size=200), np.ones(5) / 5, mode="same")
    system = np.roll(human, 2)  # moves two frames later
    mask = np.ones(200, bool)
    rs = {lag: lagged_correlation(system, human, mask, lag) for lag in range(-2, 3)}
    assert max(rs, key=rs.get) == 2 and rs[2] == pytest.approx(1.0, abs=1e-6)
    human_lost = human.copy()
    human_lost[50:60] = np.nan
    assert np.isfinite(lagged_correlation(system, human_lost, mask, 2))


def test_bilabial_agreement_counts_only_where_the_human_shuts():
    gap = np.full(20, 1.0)
    gap[5] = 0.0  # shut over the first B only
    phones = [Phone("B", 0.2, 0.24), Phone("M", 0.6, 0.64), Phone("AA", 0.3, 0.5)]
    speaking = np.ones(20, bool)
    shut = shut_at_bilabials(gap, phones, 25.0, speaking)
    assert shut.tolist() == [True, False]
    assert bilabial_agreement(np.array([True, False]), np.array([True, True])) == (0.5, 2)
    nan_gap = gap.copy()
    nan_gap[4:7] = np.nan  # a lost face never counts as shut
    assert shut_at_bilabials(nan_gap, phones, 25.0, speaking).tolist() == [False, False]


def test_serving_never_imports_the_video_extra():
    """MediaPipe and speechmesh.video are for import-video only: the servers and the CLI's animate path don't load them."""
    import subprocess
    import sys

    code = (
        "import sys; import speechmesh.server.app, speechmesh.server.grpc_server, speechmesh.pipeline, speechmesh.cli; "
        "print(sorted(m for m in sys.modules if m.startswith(('mediapipe', 'speechmesh.video', 'cv2'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_targets_take_whole_nan_rows_only(tmp_path):
    """A lost frame is a row of NaN; a partly NaN row or an infinity is a broken file, named in the error."""
    import soundfile as sf

    from speechmesh.datasets import load_dataset, load_target, write_manifest
    from speechmesh.errors import DatasetError

    sf.write(tmp_path / "a.wav", np.zeros(16000, np.float32), 16000)
    good = np.zeros((25, 52), np.float32)
    good[3] = np.nan
    np.save(tmp_path / "good.npy", good)
    partial = good.copy()
    partial[5, 7] = np.nan
    np.save(tmp_path / "partial.npy", partial)
    line = {"audio": "a.wav", "subject": "s", "split": "train", "fps": 25}
    write_manifest(
        tmp_path, [{**line, "id": "good", "target": "good.npy"}, {**line, "id": "bad", "target": "partial.npy"}]
    )
    dataset = load_dataset(f"manifest:{tmp_path}")
    target = load_target(dataset.example("good"), dataset, 25.0)
    assert np.isnan(target[3]).all() and np.isfinite(np.delete(target, 3, axis=0)).all()
    with pytest.raises(DatasetError, match="partial.npy.*only partly NaN"):
        load_target(dataset.example("bad"), dataset, 25.0)


def test_transcripts_file_must_map_names(tmp_path):
    from speechmesh.errors import VideoError
    from speechmesh.video.importer import read_transcripts

    (tmp_path / "t.json").write_text('["not", "a", "mapping"]')
    with pytest.raises(VideoError, match="must map clip names to transcripts"):
        read_transcripts(tmp_path / "t.json")
    (tmp_path / "t.txt").write_text("clip1 bin blue at f two now\n\nclip2.mp4 set red\n")
    assert read_transcripts(tmp_path / "t.txt") == {"clip1": "bin blue at f two now", "clip2": "set red"}


def test_contact_frames_shut_the_targets_lips_and_leave_the_rest_alone():
    from speechmesh.face.arkit import ARKIT_BLENDSHAPES
    from speechmesh.face.default import default_template
    from speechmesh.lipsync_metrics import lip_gap
    from speechmesh.video.targets import close_at_contact

    names = list(ARKIT_BLENDSHAPES)
    col = {n: i for i, n in enumerate(names)}
    template = default_template()
    t = 60
    opening = 0.05 + 0.15 * np.abs(np.sin(np.linspace(0, 6 * np.pi, t)))  # eye-corner units
    weights = np.zeros((t, len(names)))
    weights[:, col["jawOpen"]] = 0.05 + 2.5 * opening  # the solve opens with the speaker, never quite shut
    weights[:, col["mouthLowerDownLeft"]] = weights[:, col["mouthLowerDownRight"]] = 0.2
    contact = np.array([10, 30, 50])
    opening[contact] = 0.005  # the real lips touch here
    weights[contact, col["jawOpen"]] = 0.3  # jaw dropped behind sealed lips (as at an M)
    weights[20] = np.nan  # a lost face stays lost
    rest_opening = 0.006

    out = close_at_contact(weights, opening, rest_opening, template, names)

    gap_before, gap_after = lip_gap(np.nan_to_num(weights), template), lip_gap(np.nan_to_num(out), template)
    speaking_median = np.median(gap_after[np.isfinite(opening) & (opening > 0.05)])
    assert np.all(gap_after[contact] <= 0.02 * speaking_median)  # shut, not merely nearer
    assert np.all(out[contact, col["mouthClose"]] <= out[contact, col["jawOpen"]] + 1e-6)
    np.testing.assert_allclose(out[contact, col["jawOpen"]], 0.3, atol=1e-6)  # closed by the lips, jaw kept
    others = np.setdiff1d(np.arange(t), np.r_[contact, 20])
    np.testing.assert_allclose(out[others], weights[others], atol=1e-6)
    assert np.isnan(out[20]).all()
    assert gap_before[contact].min() > 0.2 * speaking_median  # the case was one to fix


def test_contact_scales_the_opening_channels_when_mouth_close_cannot_reach():
    from speechmesh.face.arkit import ARKIT_BLENDSHAPES
    from speechmesh.face.default import default_template
    from speechmesh.lipsync_metrics import lip_gap
    from speechmesh.video.targets import close_at_contact

    names = list(ARKIT_BLENDSHAPES)
    col = {n: i for i, n in enumerate(names)}
    template = default_template()
    opening = np.array([0.1, 0.12, 0.004, 0.11, 0.09])
    weights = np.zeros((5, len(names)))
    weights[:, col["mouthUpperUpLeft"]] = weights[:, col["mouthUpperUpRight"]] = 0.6  # no jaw: lips parted by lips
    out = close_at_contact(weights, opening, 0.005, template, names)
    assert lip_gap(out, template)[2] <= 0.02 * np.median(lip_gap(weights, template))
    assert out[2, col["mouthClose"]] == 0.0 and out[2, col["mouthUpperUpLeft"]] < 0.6
