"""The teacher rig on real speech: shapes, lip closures, pauses, loudness, visemes, affect, styles and blinks."""

from __future__ import annotations

import csv
import time

import numpy as np
import pytest

from shared_data import SPEECH
from speechmesh.alignment import align
from speechmesh.audio import SAMPLE_RATE, Audio, decode_audio, frame_count, loudness_envelope
from speechmesh.errors import InvalidWordsError, TemplateError, UnknownStyleError
from speechmesh.face.arkit import ARKIT_BLENDSHAPES, UPPER_FACE_BLENDSHAPES
from speechmesh.face.template import Template
from speechmesh.lipsync_metrics import (
    bilabial_closure,
    lip_gap,
    opening_correlation,
    pause_closure,
    pauses,
    speaking_mask,
    upper_face_activity,
)
from speechmesh.teacher import TEACHER_STYLES, TeacherStyle, add_blinks, teacher_weights
from speechmesh.words import BILABIALS, Phone, Word

IDX = {n: i for i, n in enumerate(ARKIT_BLENDSHAPES)}
MOUTH = [i for n, i in IDX.items() if n.startswith(("jaw", "mouth", "tongue"))]


@pytest.fixture(scope="module")
def clips():
    """Every clip of shared/speech with its pocketsphinx alignment to the manifest transcript."""
    if not (SPEECH / "manifest.tsv").is_file():
        pytest.skip(f"shared speech clips not found at {SPEECH}")
    out = []
    with open(SPEECH / "manifest.tsv", newline="") as f:
        for row in csv.DictReader(f, delimiter="\t"):
            audio = decode_audio(SPEECH / row["file"])
            alignment = align(audio, row["transcript"])
            assert alignment.ok, (row["file"], alignment.message)
            out.append((row["file"], audio, alignment.words, alignment.phones))
    return out


def _proxy_template() -> Template:
    """Two lip landmarks moved along Y by the ARKit shapes that open or close the lips (mm), as on a real head:
    mouthClose undoes jawOpen's lip separation, so mouthClose = jawOpen shuts the lips."""
    moves = {
        "jawOpen": (0.0, -10.0), "mouthClose": (-3.0, 7.0), "mouthLowerDownLeft": (0.0, -1.5),
        "mouthLowerDownRight": (0.0, -1.5), "mouthUpperUpLeft": (1.2, 0.0), "mouthUpperUpRight": (1.2, 0.0),
        "mouthFunnel": (1.0, -1.5), "mouthPucker": (0.2, -0.2), "mouthRollLower": (0.0, 1.0),
        "mouthRollUpper": (-0.8, 0.0), "mouthShrugLower": (0.0, 1.0), "mouthShrugUpper": (0.5, 0.0),
        "mouthSmileLeft": (0.2, -0.1), "mouthSmileRight": (0.2, -0.1), "mouthPressLeft": (-0.2, 0.2),
        "mouthPressRight": (-0.2, 0.2),
    }  # fmt: skip
    basis = np.zeros((len(ARKIT_BLENDSHAPES), 2, 3), np.float32)
    for name, (upper, lower) in moves.items():
        basis[IDX[name], :, 1] = (upper, lower)
    return Template("lip-proxy", np.zeros((2, 3), np.float32), np.zeros((0, 3), np.int32), basis,
                    list(ARKIT_BLENDSHAPES), landmarks={"upper_lip_mid": 0, "lower_lip_mid": 1})  # fmt: skip


@pytest.fixture(scope="module")
def head() -> Template:
    """The default head when it is available, else a two-landmark stand-in with ARKit's lip conventions."""
    try:
        from speechmesh.face.default import default_template

        return default_template()
    except (ImportError, TemplateError):
        return _proxy_template()


# ---------------------------------------------------------------- output contract


@pytest.mark.parametrize("fps", [25.0, 30.0, 60.0])
def test_shape_range_and_frame_count(clips, fps):
    for name, audio, words, phones in clips:
        w = teacher_weights(audio, words, phones, fps=fps)
        assert w.shape == (round(audio.duration * fps), 52) == (frame_count(audio.duration, fps), 52), name
        assert w.dtype == np.float32
        assert np.isfinite(w).all() and w.min() >= 0.0 and w.max() <= 1.0
        assert w[:, IDX["jawOpen"]].max() > 0.2, "the jaw moves during speech"


def test_deterministic(clips):
    _, audio, words, phones = clips[0]
    a = teacher_weights(audio, words, phones, 30.0, "lively")
    b = teacher_weights(audio, words, phones, 30.0, "lively")
    assert np.array_equal(a, b)


def test_blinks_are_not_in_the_targets(clips):
    for _, audio, words, phones in clips:
        w = teacher_weights(audio, words, phones)
        assert not w[:, [IDX["eyeBlinkLeft"], IDX["eyeBlinkRight"]]].any()


def test_mouthclose_never_exceeds_jawopen(clips):
    # Past jawOpen, mouthClose pushes the lips through each other on an ARKit rig.
    for style in TEACHER_STYLES:
        _, audio, words, phones = clips[3]
        w = teacher_weights(audio, words, phones, 25.0, style)
        assert (w[:, IDX["mouthClose"]] <= w[:, IDX["jawOpen"]] + 1e-6).all(), style


def test_faster_than_a_tenth_of_real_time(clips):
    _, audio, words, phones = clips[0]
    teacher_weights(audio, words, phones)  # warm-up: librosa compiles its YIN kernels once per process
    start = time.perf_counter()
    total = 0.0
    for _, audio, words, phones in clips:
        teacher_weights(audio, words, phones, 60.0)
        total += audio.duration
    assert (time.perf_counter() - start) / total < 0.1


# ---------------------------------------------------------------- lip-sync metrics on real speech


@pytest.mark.parametrize("fps", [25.0, 60.0])
def test_bilabials_close_the_lips(clips, head, fps):
    closed, count = 0.0, 0
    for _, audio, words, phones in clips:
        gap = lip_gap(teacher_weights(audio, words, phones, fps), head)
        n = sum(p.phone in BILABIALS for p in phones)
        if n:
            closed += bilabial_closure(gap, phones, fps, speaking_mask(words, len(gap), fps)) * n
            count += n
    assert count >= 15
    assert closed / count >= 0.8


@pytest.mark.parametrize("fps", [25.0, 60.0])
def test_pauses_are_closed(clips, head, fps):
    shares, frames = [], 0
    for _, audio, words, phones in clips:
        gap = lip_gap(teacher_weights(audio, words, phones, fps), head)
        share = pause_closure(gap, words, fps)
        if np.isfinite(share):
            n = sum(int((b - a) * fps) for a, b in pauses(words, audio.duration))
            shares.append(share * n)
            frames += n
    assert frames > 50
    assert sum(shares) / frames >= 0.8


def test_mouth_relaxes_fully_inside_long_pauses(clips):
    for name, audio, words, phones in clips:
        w = teacher_weights(audio, words, phones, 25.0)
        centres = (np.arange(len(w)) + 0.5) / 25.0
        for a, b in pauses(words, audio.duration, 0.5):
            inner = (centres > a + 0.2) & (centres < b - 0.2)  # anticipation of the next word reaches ~200 ms
            if inner.any():
                assert w[inner][:, MOUTH].max() < 0.03, name


def test_lip_opening_follows_loudness(clips, head):
    corrs = []
    for name, audio, words, phones in clips:
        gap = lip_gap(teacher_weights(audio, words, phones, 25.0), head)
        r = opening_correlation(gap, loudness_envelope(audio, 25.0, window_s=0.04))
        assert r > 0.35, name
        corrs.append(r)
    assert np.mean(corrs) >= 0.5


def test_upper_face_moves(clips):
    for name, audio, words, phones in clips:
        w = teacher_weights(audio, words, phones, 25.0)
        assert upper_face_activity(w, ARKIT_BLENDSHAPES) > 0.01, name
        upper = [IDX[n] for n in UPPER_FACE_BLENDSHAPES if not n.startswith("eyeBlink")]
        assert w[:, upper].std(axis=0).max() > 0.05, name


def _centre_frames(phones, labels, fps, n):
    return [min(n - 1, int(0.5 * (p.start + p.end) * fps)) for p in phones if p.phone in labels]


def test_labiodentals_tuck_the_lower_lip(clips):
    values, medians = [], []
    for _, audio, words, phones in clips:
        w = teacher_weights(audio, words, phones, 60.0)
        roll = w[:, IDX["mouthRollLower"]]
        values += list(roll[_centre_frames(phones, ("F", "V"), 60.0, len(w))])
        medians.append(np.median(roll[speaking_mask(words, len(w), 60.0)]))
    assert len(values) >= 5
    assert np.mean(np.array(values) >= 0.3) >= 0.8
    assert np.median(values) > 3 * max(medians)


def test_rounded_vowels_pucker_or_funnel_above_their_neighbours(clips):
    rounded, unrounded = ("UW", "OW", "W"), {"IY", "IH", "EY", "EH", "AE", "AA", "AH", "AY", "T", "D", "S", "Z", "N"}
    wins = []
    for _, audio, words, phones in clips:
        w = teacher_weights(audio, words, phones, 60.0)
        lips = w[:, IDX["mouthFunnel"]] + w[:, IDX["mouthPucker"]]
        at = dict(zip(phones, lips[_centre_frames(phones, {q.phone for q in phones}, 60.0, len(w))], strict=True))
        for i, p in enumerate(phones):
            if p.phone not in rounded:
                continue
            neighbours = [q for q in phones[max(0, i - 2) : i + 3] if q.phone in unrounded]
            if neighbours:
                wins.append(at[p] > max(at[q] for q in neighbours))
    assert len(wins) >= 8
    assert np.mean(wins) >= 0.8


def test_neighbouring_phones_blend(clips):
    # Anticipatory rounding: the S of "soup" is already rounded, the S of "seep" spread; both keep the teeth close.
    _, audio, _, _ = clips[0]
    fps = 100.0
    soup = teacher_weights(audio, [], [Phone("S", 0.30, 0.45), Phone("UW", 0.45, 0.70), Phone("P", 0.70, 0.80)], fps)
    seep = teacher_weights(audio, [], [Phone("S", 0.30, 0.45), Phone("IY", 0.45, 0.70), Phone("P", 0.70, 0.80)], fps)
    s_centre = int(0.375 * fps)
    assert soup[s_centre, IDX["mouthPucker"]] > seep[s_centre, IDX["mouthPucker"]] + 0.1
    assert seep[s_centre, IDX["mouthStretchLeft"]] > soup[s_centre, IDX["mouthStretchLeft"]]
    assert soup[int(0.6 * fps), IDX["mouthPucker"]] > 0.4
    # no step anywhere: the blend is continuous between phones
    assert np.abs(np.diff(soup[:, MOUTH], axis=0)).max() < 0.12


def test_audio_without_phones_still_follows_loudness(clips, head):
    _, audio, words, _ = clips[0]
    w = teacher_weights(audio, words, [], 25.0)
    gap = lip_gap(w, head)
    assert opening_correlation(gap, loudness_envelope(audio, 25.0)) >= 0.5
    assert pause_closure(gap, words, 25.0) >= 0.8


# ---------------------------------------------------------------- styles


def test_at_least_eight_distinct_styles():
    assert len(TEACHER_STYLES) >= 8
    params = {tuple(v for k, v in vars(s).items() if k != "name") for s in TEACHER_STYLES.values()}
    assert len(params) == len(TEACHER_STYLES)
    for name in ("neutral", "calm", "lively", "warm", "tense", "stern", "expressive", "soft"):
        assert TEACHER_STYLES[name].name == name


def test_styles_change_the_motion_in_their_direction(clips):
    _, audio, words, phones = clips[0]
    out = {s: teacher_weights(audio, words, phones, 25.0, s) for s in TEACHER_STYLES}

    def p95(style, *names):
        return float(np.percentile(out[style][:, [IDX[n] for n in names]].mean(axis=1), 95))

    def mean(style, *names):
        return float(out[style][:, [IDX[n] for n in names]].mean())

    assert p95("lively", "jawOpen") > 1.4 * p95("calm", "jawOpen")
    assert mean("warm", "mouthSmileLeft", "mouthSmileRight") > mean("neutral", "mouthSmileLeft") + 0.15
    assert mean("stern", "browDownLeft", "browDownRight") > mean("neutral", "browDownLeft") + 0.1
    assert mean("stern", "mouthFrownLeft") > mean("neutral", "mouthFrownLeft") + 0.05
    assert p95("tense", "mouthPressLeft") > 2 * p95("soft", "mouthPressLeft")
    brows = ("browInnerUp", "browOuterUpLeft")
    assert out["expressive"][:, [IDX[n] for n in brows]].std() > 2 * out["calm"][:, [IDX[n] for n in brows]].std()
    assert p95("mumbled", "mouthFunnel", "mouthPucker", "mouthStretchLeft") < 0.7 * p95(
        "crisp", "mouthFunnel", "mouthPucker", "mouthStretchLeft"
    )


def test_every_style_keeps_lip_closures(clips, head):
    for style in TEACHER_STYLES:
        for _, audio, words, phones in clips[:5]:
            gap = lip_gap(teacher_weights(audio, words, phones, 25.0, style), head)
            assert bilabial_closure(gap, phones, 25.0, speaking_mask(words, len(gap), 25.0)) >= 0.8, style


def test_style_object_and_errors(clips):
    _, audio, words, phones = clips[1]
    custom = TeacherStyle("mine", jaw_range=2.0)
    assert teacher_weights(audio, words, phones, 25.0, custom)[:, IDX["jawOpen"]].max() > \
        teacher_weights(audio, words, phones, 25.0, "neutral")[:, IDX["jawOpen"]].max()  # fmt: skip
    with pytest.raises(UnknownStyleError, match="valid styles are: neutral"):
        teacher_weights(audio, words, phones, 25.0, "grumpy")
    with pytest.raises(UnknownStyleError, match="lip_tension must be between 0 and 1"):
        TeacherStyle("bad", lip_tension=2.0)
    with pytest.raises(InvalidWordsError, match=r"phones\[0\] ends .* before it starts"):
        teacher_weights(audio, words, [Phone("AA", 0.5, 0.2)], 25.0)
    with pytest.raises(InvalidWordsError, match="not a finite number"):
        teacher_weights(audio, [Word("hi", float("nan"), 1.0)], phones, 25.0)
    with pytest.raises(ValueError, match="fps must be a positive"):
        teacher_weights(audio, words, phones, 0.0)


def test_phone_labels_with_stress_digits_and_unknown_labels(clips):
    _, audio, words, phones = clips[1]
    plain = teacher_weights(audio, words, phones)
    stressed = [Phone(p.phone.lower() + ("1" if p.phone[0] in "AEIOU" else ""), p.start, p.end, p.word_index)
                for p in phones]  # fmt: skip
    assert np.array_equal(plain, teacher_weights(audio, words, stressed))
    odd = teacher_weights(audio, words, [Phone("+NOISE+", 0.5, 0.9)])
    assert np.isfinite(odd).all() and odd.max() <= 1.0


# ---------------------------------------------------------------- affect from text


def _hand_timed(text: str, start: float = 0.3, step: float = 0.45) -> list[Word]:
    return [Word(w, start + i * step, start + i * step + 0.38) for i, w in enumerate(text.split())]


@pytest.fixture(scope="module")
def murmur() -> Audio:
    """3.5 s of speech-like amplitude-modulated noise at 4 syllables a second (a neutral carrier for text)."""
    rng = np.random.default_rng(0)
    t = np.arange(int(3.5 * SAMPLE_RATE)) / SAMPLE_RATE
    envelope = 0.5 * (1 + np.sin(2 * np.pi * 4 * t)) * (t > 0.3) * (t < 3.2)
    return Audio((0.1 * envelope * rng.standard_normal(t.size)).astype(np.float32))


def test_positive_and_negative_sentences_move_smile_and_frown(murmur):
    happy = teacher_weights(murmur, _hand_timed("what a wonderful happy lovely day"), [], 25.0)
    sad = teacher_weights(murmur, _hand_timed("what a terrible sad awful day"), [], 25.0)
    flat = teacher_weights(murmur, _hand_timed("the table is in the kitchen"), [], 25.0)

    def m(w, *names):
        return float(w[:, [IDX[n] for n in names]].mean())

    smile = ("mouthSmileLeft", "mouthSmileRight", "cheekSquintLeft", "cheekSquintRight")
    frown = ("mouthFrownLeft", "mouthFrownRight")
    brows = ("browDownLeft", "browDownRight", "browInnerUp")
    assert m(happy, *smile) > m(flat, *smile) + 0.1 and m(happy, *smile) > m(sad, *smile) + 0.1
    assert m(sad, *frown) > m(flat, *frown) + 0.08 and m(sad, *frown) > m(happy, *frown) + 0.08
    assert m(sad, *brows) > m(happy, *brows) + 0.03
    assert m(flat, *smile) < 0.02 and m(flat, *frown) < 0.02


def test_negation_flips_the_affect(murmur):
    happy = teacher_weights(murmur, _hand_timed("i am really happy today"), [], 25.0)
    not_happy = teacher_weights(murmur, _hand_timed("i am not happy today"), [], 25.0)
    smile = [IDX["mouthSmileLeft"], IDX["mouthSmileRight"]]
    frown = [IDX["mouthFrownLeft"], IDX["mouthFrownRight"]]
    assert happy[:, smile].mean() > not_happy[:, smile].mean() + 0.1
    assert not_happy[:, frown].mean() > happy[:, frown].mean() + 0.05


def test_affect_has_smooth_onsets_and_decays(murmur):
    w = teacher_weights(murmur, _hand_timed("wonderful"), [], 60.0)
    smile = w[:, IDX["mouthSmileLeft"]]
    assert smile.max() > 0.3
    assert np.abs(np.diff(smile)).max() < 0.06  # no jumps between frames at 60 fps
    rise = np.argmax(smile > 0.05)
    assert (np.argmax(smile) - rise) / 60.0 > 0.1  # builds up over more than 100 ms
    centres = (np.arange(len(w)) + 0.5) / 60.0
    assert smile[(centres > 1.0) & (centres < 1.2)].min() > 0.05  # still fading 0.3 s after the word


# ---------------------------------------------------------------- blinks


def test_blinks_are_seeded_and_touch_only_the_blink_channels():
    w = np.random.default_rng(1).uniform(0, 0.2, (25 * 60, 52)).astype(np.float32)
    w[:, [IDX["eyeBlinkLeft"], IDX["eyeBlinkRight"]]] = 0.0
    a = add_blinks(w, ARKIT_BLENDSHAPES, 25.0, seed=3)
    assert np.array_equal(a, add_blinks(w, ARKIT_BLENDSHAPES, 25.0, seed=3))
    assert not np.array_equal(a, add_blinks(w, ARKIT_BLENDSHAPES, 25.0, seed=4))
    others = [i for i in range(52) if i not in (IDX["eyeBlinkLeft"], IDX["eyeBlinkRight"])]
    assert np.array_equal(a[:, others], w[:, others])
    assert np.array_equal(a[:, IDX["eyeBlinkLeft"]], a[:, IDX["eyeBlinkRight"]])
    assert w.dtype == a.dtype and not w[:, IDX["eyeBlinkLeft"]].any()  # the input is not modified


@pytest.mark.parametrize("fps", [25.0, 60.0])
def test_blinks_have_natural_rate_and_shape(fps):
    minutes = 10
    w = np.zeros((int(minutes * 60 * fps), 52), np.float32)
    blink = add_blinks(w, ARKIT_BLENDSHAPES, fps, seed=0, rate_per_min=17.0)[:, IDX["eyeBlinkLeft"]]
    onsets = np.flatnonzero((blink[1:] >= 0.5) & (blink[:-1] < 0.5))
    assert 17 * minutes * 0.75 <= len(onsets) <= 17 * minutes * 1.25
    assert np.diff(onsets).min() / fps >= 0.5  # refractory gap
    peaks = [blink[i : i + int(0.3 * fps)].max() for i in onsets]
    assert min(peaks) >= 0.85  # every blink shows closed, whatever the frame rate
    if fps == 60.0:  # closing (~100 ms) is faster than opening (~200 ms)
        closing = [np.argmax(blink[i - 12 : i + 12]) - np.argmax(blink[i - 12 : i + 12] > 0.05) for i in onsets[1:20]]
        opening = [np.argmax(blink[i : i + 40] < 0.05) - np.argmax(blink[i : i + 40]) for i in onsets[1:20]]
        assert np.mean(opening) > 1.4 * np.mean(closing)


def test_blinks_wait_while_the_eyes_are_wide():
    w = np.zeros((25 * 60, 52), np.float32)
    w[:, [IDX["eyeWideLeft"], IDX["eyeWideRight"]]] = 0.6
    assert not add_blinks(w, ARKIT_BLENDSHAPES, 25.0)[:, IDX["eyeBlinkLeft"]].any()
    with pytest.raises(ValueError, match="needs the columns eyeBlinkLeft, eyeBlinkRight"):
        add_blinks(w[:, 14:20], ARKIT_BLENDSHAPES[14:20], 25.0)


# ---------------------------------------------------------------- the metric functions themselves


def test_lip_gap_on_a_two_vertex_face():
    t = _proxy_template()
    w = np.zeros((4, 52), np.float32)
    w[1, IDX["jawOpen"]] = 0.5  # lower lip drops 5 mm
    w[2, IDX["jawOpen"]] = w[2, IDX["mouthClose"]] = 0.5  # closed over an open jaw
    w[3, IDX["mouthClose"]] = 1.0  # lips pushed through each other: still closed, not open
    assert np.allclose(lip_gap(w, t), [0.0, 5.0, 0.0, 0.0], atol=1e-5)
    bad = Template("no-lips", t.vertices, t.faces, t.basis, t.basis_names, landmarks={})
    with pytest.raises(TemplateError, match="upper_lip_mid"):
        lip_gap(w, bad)


def test_metric_functions_on_known_inputs():
    fps = 10.0
    words = [Word("a", 0.0, 1.0), Word("b", 1.5, 2.0)]  # a 0.5 s pause from 1.0 to 1.5 s
    gap = np.ones(20)
    gap[10:15] = 0.1  # closed through the pause (frame centres 1.05 .. 1.45)
    gap[3] = 0.0
    assert pause_closure(gap, words, fps) == 1.0
    gap[14] = 1.0
    assert pause_closure(gap, words, fps) == pytest.approx(0.8)
    phones = [Phone("M", 0.3, 0.4), Phone("AA", 0.4, 0.6), Phone("B", 0.6, 0.7)]
    assert bilabial_closure(gap, phones, fps, speaking_mask(words, 20, fps)) == 0.5
    assert np.isnan(bilabial_closure(gap, phones[1:2], fps, speaking_mask(words, 20, fps)))
    assert opening_correlation(np.arange(5.0), 2 * np.arange(5.0) + 1) == pytest.approx(1.0)
    assert np.isnan(opening_correlation(np.ones(5), np.arange(5.0)))
    flat = np.zeros((10, 52))
    assert upper_face_activity(flat) == 0.0
    flat[::2, IDX["browInnerUp"]] = 0.9
    assert upper_face_activity(flat) == pytest.approx(0.45 / 9)
