"""Emotion control (#18) below the front ends: parsing, time codes, the FACS expressions and their lip closures,
the network's emotion input (warm start, training, ONNX export), the pipeline and auto mode, on real speech."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
import soundfile as sf

from shared_data import SPEECH
from speechmesh.audio import decode_audio
from speechmesh.emotion import (
    AUTO,
    EMOTIONS,
    N_EMOTIONS,
    EmotionTrack,
    InvalidEmotionError,
    check_strength,
    emotion_vector,
    parse_emotion,
)
from speechmesh.face.arkit import ARKIT_BLENDSHAPES
from speechmesh.teacher.expressions import EXPRESSIONS, apply_emotion, expand, expression_matrix, lips_shut

INDEX = {n: i for i, n in enumerate(ARKIT_BLENDSHAPES)}


def speech_rows() -> list[dict]:
    with open(SPEECH / "manifest.tsv") as f:
        return list(csv.DictReader(f, delimiter="\t"))


def one_hot(name: str, weight: float = 1.0) -> np.ndarray:
    vec = np.zeros(N_EMOTIONS)
    vec[EMOTIONS.index(name)] = weight
    return vec


# ---------------------------------------------------------------- parsing


def test_every_form_of_the_emotion_input_becomes_a_track():
    assert parse_emotion(None) == AUTO and parse_emotion("") == AUTO and parse_emotion(" Auto ") == AUTO
    assert parse_emotion("neutral").is_neutral
    joy = parse_emotion("JOY")
    assert np.array_equal(joy.values[0], one_hot("joy")) and joy.times.tolist() == [0.0]
    mix = parse_emotion({"joy": 0.6, "amazement": 0.3, "neutral": 0.1})
    assert np.allclose(mix.values[0], one_hot("joy", 0.6) + one_hot("amazement", 0.3))
    assert np.array_equal(parse_emotion('{"joy": 0.6, "amazement": 0.3}').values, mix.values)
    keys = [{"time": 0.0, "emotion": {"joy": 0.8}}, {"time": 2.5, "emotion": "sadness"}]
    track = parse_emotion(keys, duration=3.0)
    assert track.times.tolist() == [0.0, 2.5]
    assert np.array_equal(parse_emotion(json.dumps(keys), duration=3.0).values, track.values)
    assert track.to_json() == [{"time": 0.0, "emotion": {"joy": 0.8}}, {"time": 2.5, "emotion": {"sadness": 1.0}}]
    assert parse_emotion(track.to_json(), duration=3.0).to_json() == track.to_json()  # what is reported can be sent


def test_time_codes_are_interpolated_and_held_outside():
    track = parse_emotion([{"time": 1.0, "emotion": {"joy": 1.0}}, {"time": 3.0, "emotion": {"sadness": 0.5}}])
    at = track.at(np.array([0.0, 1.0, 2.0, 3.0, 9.0]))
    joy, sad = EMOTIONS.index("joy"), EMOTIONS.index("sadness")
    assert np.allclose(at[:, joy], [1.0, 1.0, 0.5, 0.0, 0.0])
    assert np.allclose(at[:, sad], [0.0, 0.0, 0.25, 0.5, 0.5])
    frames = track.frames(100, 25.0, strength=0.5)  # frame centres, scaled
    assert frames.shape == (100, N_EMOTIONS) and frames.dtype == np.float32
    assert np.isclose(frames[49, joy], 0.5 * np.interp(49.5 / 25, [1, 3], [1, 0]))


@pytest.mark.parametrize(("spec", "message"), [
    ("grumpy", "unknown emotion 'grumpy'; valid emotions are: amazement"),
    ({"joy": 1.5}, "weights must be from 0 to 1"),
    ({"joy": -0.1}, "weights must be from 0 to 1"),
    ({"joy": "lots"}, "must be a number from 0 to 1"),
    ({"joy": True}, "must be a number from 0 to 1"),
    ({"joy": float("nan")}, "must be a number from 0 to 1"),
    ("{joy", "emotion is not valid JSON"),
    ([], "needs at least one time code"),
    ([{"time": 0.0}], 'must be an object {"time": seconds, "emotion": ...}'),
    ([{"time": 1.0, "emotion": "joy"}, {"time": 0.5, "emotion": "anger"}], "time codes must be in increasing order"),
    ([{"time": 1.0, "emotion": "joy"}, {"time": 1.0, "emotion": "anger"}], "time codes must be in increasing order"),
    ([{"time": -1, "emotion": "joy"}], "time must be a number of seconds ≥ 0"),
    ([{"time": 9.0, "emotion": "joy"}], "is past the end of the audio (3.000 s)"),
    (42, "emotion must be a name, a mix"),
])  # fmt: skip
def test_bad_emotions_are_refused_with_what_to_fix(spec, message):
    with pytest.raises(InvalidEmotionError) as info:
        parse_emotion(spec, duration=3.0)
    assert message in info.value.detail
    assert info.value.http_status == 400 and info.value.grpc_code == "INVALID_ARGUMENT"


def test_emotion_strength_is_checked():
    assert check_strength(0) == 0.0 and check_strength(1) == 1.0 and check_strength(0.25) == 0.25
    for bad in (1.01, -0.5, "1", None, float("inf"), True):
        with pytest.raises(InvalidEmotionError, match="emotion_strength"):
            check_strength(bad)


# ---------------------------------------------------------------- the expressions


def test_each_emotion_is_a_distinct_expression_with_its_signature_in_it():
    m = expression_matrix()
    assert m.shape == (N_EMOTIONS, 52) and (m >= 0).all()
    unit = m / np.linalg.norm(m, axis=1, keepdims=True)
    cosine = unit @ unit.T - np.eye(N_EMOTIONS)
    assert cosine.max() < 0.7, "two emotions look alike"
    for e, expression in EXPRESSIONS.items():
        for channel in (c for s in expression.signature for c in expand(s)):
            assert m[EMOTIONS.index(e), INDEX[channel]] > 0, (e, channel)
        assert expression.action_units.startswith("AU")


def test_the_docs_table_is_the_code_table():
    from shared_data import REPO

    text = (REPO / "docs" / "emotion.md").read_text()
    for e, expression in EXPRESSIONS.items():
        row = next((line for line in text.splitlines() if line.startswith(f"| {e} |")), None)
        assert row is not None, f"docs/emotion.md has no row for {e}"
        assert expression.action_units in row
        for name, weight in expression.channels.items():
            assert f"{name} {weight:g}" in row, (e, name)


@pytest.fixture(scope="module")
def speech():
    """A real clip's teacher weights and its phones."""
    from speechmesh.features import extract_features
    from speechmesh.teacher.rig import teacher_weights

    row = speech_rows()[0]
    audio = decode_audio(SPEECH / row["file"])
    f = extract_features(audio, fps=25.0, text=row["transcript"], word_vectors=False)
    return audio, f, teacher_weights(audio, f.words, f.phones, 25.0)


@pytest.mark.parametrize("emotion", EMOTIONS)
def test_an_emotion_adds_its_expression_and_keeps_the_lips_shut_where_speech_shuts_them(speech, emotion):
    from speechmesh.face.default import default_template
    from speechmesh.lipsync_metrics import lip_gap

    _, f, neutral = speech
    frames = np.tile(one_hot(emotion), (len(neutral), 1)).astype(np.float32)
    out = apply_emotion(neutral, ARKIT_BLENDSHAPES, frames)
    assert out.shape == neutral.shape and out.min() >= 0 and out.max() <= 1
    sig = [INDEX[c] for s in EXPRESSIONS[emotion].signature for c in expand(s)]
    assert out[:, sig].mean() > neutral[:, sig].mean() + 0.1
    shut = lips_shut(neutral, ARKIT_BLENDSHAPES) > 0.95
    assert shut.sum() > 10
    template = default_template()
    gap_before, gap_after = lip_gap(neutral, template), lip_gap(out, template)
    assert np.all(gap_after[shut] <= gap_before[shut] + 1e-4), "the emotion opened lips the speech had shut"


def test_the_teacher_renders_emotions_and_is_unchanged_without_one(speech):
    from speechmesh.teacher.rig import teacher_weights

    audio, f, neutral = speech
    assert np.array_equal(teacher_weights(audio, f.words, f.phones, 25.0, emotion=None), neutral)
    zeros = np.zeros((len(neutral), N_EMOTIONS), np.float32)
    assert np.allclose(teacher_weights(audio, f.words, f.phones, 25.0, emotion=zeros), neutral, atol=1e-6)
    angry = teacher_weights(audio, f.words, f.phones, 25.0, emotion=zeros + one_hot("anger").astype(np.float32))
    assert angry[:, INDEX["browDownLeft"]].mean() > neutral[:, INDEX["browDownLeft"]].mean() + 0.5


# ---------------------------------------------------------------- the network's emotion input


def tiny_config(**overrides):
    from speechmesh.model_config import ModelConfig

    return ModelConfig(n_mels=16, text_dim=8, n_styles=2, output_dim=52, conv_channels=8, audio_dim=8,
                       text_hidden=8, text_dim_out=4, decoder_dim=8, decoder_lstm_hidden=8, **overrides)  # fmt: skip


def test_the_model_takes_an_emotion_per_frame_and_none_is_neutral():
    import torch

    from speechmesh.model import JointAudioTextModel

    torch.manual_seed(0)
    model = JointAudioTextModel(tiny_config(n_emotions=N_EMOTIONS)).eval()
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.3)
    b, t = 2, 30
    args = (torch.randn(b, t, 16), torch.randn(b, t, 8), torch.full((b, 2), 0.5), torch.tensor([30, 21]), torch.ones(b))
    with torch.no_grad():
        none = model(*args)
        zeros = model(*args, torch.zeros(b, t, N_EMOTIONS))
        joy = model(*args, torch.from_numpy(np.tile(one_hot("joy"), (b, t, 1))).float())
    assert torch.equal(none, zeros)
    assert (joy - none)[:, :21].abs().mean() > 1e-2
    assert torch.all(joy[1, 21:] == 0), "padding must stay zero"


def test_warm_start_from_a_model_without_emotions_begins_as_that_model(tmp_path):
    import torch

    from speechmesh.inference import collate, run_torch
    from speechmesh.model import JointAudioTextModel
    from speechmesh.modeldir import ModelCard, save_model_dir
    from speechmesh.training import warm_start

    torch.manual_seed(0)
    old = JointAudioTextModel(tiny_config())
    card = ModelCard(id="old", config=old.cfg, fps=25.0, output_space="weights", basis_names=list(ARKIT_BLENDSHAPES),
                     template="default", styles=["a", "b"], text_model="minilm")  # fmt: skip
    save_model_dir(tmp_path, old, card)
    new = JointAudioTextModel(tiny_config(n_emotions=N_EMOTIONS))
    warm_start(new, ["a", "b"], tmp_path)
    from speechmesh.features import ClipFeatures

    rng = np.random.default_rng(1)
    f = ClipFeatures(rng.normal(size=(40, 16)).astype(np.float32), rng.normal(size=(40, 8)).astype(np.float32),
                     [], [], True)  # fmt: skip
    style = np.array([1.0, 0.0], np.float32)
    before = run_torch(old.eval(), collate([(f, style)]))
    after = run_torch(new.eval(), collate([(f, style, np.tile(one_hot("fear"), (40, 1)).astype(np.float32))]))
    assert np.allclose(before, after, atol=1e-6), "new emotion weights must start at zero"


def test_training_with_emotions_teaches_the_input_and_exports_it_to_onnx(tmp_path, capsys):
    """A few epochs on real clips whose targets are the teacher's: the card has the input, the ONNX graph takes it
    and matches torch with it, and the served model obeys it through the network, not the rig."""
    from speechmesh.cli import main
    from speechmesh.features import extract_features
    from speechmesh.modeldir import read_card
    from speechmesh.pipeline import AnimateRequest, Pipeline, PipelineSettings
    from speechmesh.teacher.rig import teacher_weights

    root = tmp_path / "data"
    root.mkdir()
    rows = []
    for i, r in enumerate(sorted(speech_rows(), key=lambda r: float(r["duration_s"]))[:4]):
        audio = decode_audio(SPEECH / r["file"])
        f = extract_features(audio, fps=25.0, text=r["transcript"], word_vectors=False)
        np.save(root / f"t{i}.npy", teacher_weights(audio, f.words, f.phones, 25.0))
        shutil.copy(SPEECH / r["file"], root / r["file"])
        rows.append({"id": f"c{i}", "audio": r["file"], "text": r["transcript"], "target": f"t{i}.npy",
                     "subject": "neutral", "split": "train" if i < 3 else "val", "fps": 25})  # fmt: skip
    (root / "manifest.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (root / "dataset.json").write_text(json.dumps({"output_space": "weights", "fps": 25, "template": "default",
                                                   "basis_names": list(ARKIT_BLENDSHAPES)}))  # fmt: skip
    common = ["--dataset", f"manifest:{root}", "--emotion-share", "1.0", "--cache", str(tmp_path / "cache")]
    first = tmp_path / "first"
    assert main(["train", *common, "--out", str(first), "--epochs", "1"]) == 0
    card = read_card(first)
    assert card.config.n_emotions == N_EMOTIONS and card.training["emotion_share"] == 1.0
    capsys.readouterr()
    assert main(["export-onnx", str(first)]) == 0
    assert json.loads(capsys.readouterr().out)["max_abs_diff_vs_torch"] <= 1e-4  # with a random emotion input

    # Only the emotion input's weights trained on: without emotion the model answers exactly as the first did.
    out = tmp_path / "emotion_only"
    assert main(["train", *common, "--out", str(out), "--epochs", "10", "--lr", "2e-2", "--init-from", str(first),
                 "--emotion-only"]) == 0  # fmt: skip
    assert read_card(out).training["emotion_only"] is True
    assert main(["export-onnx", str(out)]) == 0
    audio = (SPEECH / rows[0]["audio"]).read_bytes()

    def run(model_dir, emotion):
        return Pipeline(PipelineSettings(model_dir=model_dir)).run(AnimateRequest(audio, text=rows[0]["text"],
                                                                                  emotion=emotion))  # fmt: skip

    neutral = run(out, "neutral")
    assert np.allclose(neutral.weights, run(first, "neutral").weights, atol=1e-5)
    assert neutral.metadata["emotion"] == {"source": "neutral", "strength": 1.0, "applied_by": None,
                                           "track": [{"time": 0.0, "emotion": {}}]}  # fmt: skip
    joy = run(out, "joy")
    assert joy.metadata["emotion"]["applied_by"] == "network"
    smile = [INDEX["mouthSmileLeft"], INDEX["mouthSmileRight"], INDEX["cheekSquintLeft"], INDEX["cheekSquintRight"]]
    assert joy.weights[:, smile].mean() > neutral.weights[:, smile].mean() + 0.02
    assert not np.allclose(joy.weights, run(first, "joy").weights, atol=1e-3), "the emotion weights did not train"


def test_training_refuses_emotions_on_targets_without_arkit_channels(tmp_path):
    from speechmesh.errors import DatasetError
    from speechmesh.training import TrainSettings, train

    root = tmp_path / "data"
    root.mkdir()
    r = speech_rows()[0]
    shutil.copy(SPEECH / r["file"], root / r["file"])
    n = round(sf.info(str(SPEECH / r["file"])).duration * 25)
    np.save(root / "t.npy", np.zeros((n, 3), np.float32))
    (root / "manifest.jsonl").write_text(json.dumps({"id": "c", "audio": r["file"], "target": "t.npy", "subject": "a",
                                                     "split": "train", "fps": 25}) + "\n")  # fmt: skip
    (root / "dataset.json").write_text(
        json.dumps({"output_space": "weights", "fps": 25, "basis_names": ["a", "b", "c"]})
    )
    with pytest.raises(DatasetError, match="emotion_share needs ARKit-weight targets"):
        train(f"manifest:{root}", tmp_path / "m", TrainSettings(epochs=1, emotion_share=0.5))
    with pytest.raises(ValueError, match="emotion_share must be a probability"):
        TrainSettings(emotion_share=1.5)


def test_sampled_training_emotions_cover_single_mixed_and_time_coded_inputs():
    from speechmesh.training import sample_emotion_frames

    rng = np.random.default_rng(0)
    kinds = set()
    for _ in range(200):
        f = sample_emotion_frames(75, 25.0, rng)
        assert f.shape == (75, N_EMOTIONS) and f.min() >= 0 and f.max() <= 1
        changing = not np.allclose(f, f[:1])
        kinds.add("time-coded" if changing else f"{int((f[0] > 0).sum())} emotions")
    assert {"1 emotions", "2 emotions", "time-coded"} <= kinds


# ---------------------------------------------------------------- the pipeline and auto mode


@pytest.fixture(scope="module")
def pipeline():
    from speechmesh.pipeline import Pipeline

    return Pipeline()


@pytest.mark.parametrize("backend", ["model", "procedural"])
def test_the_pipeline_obeys_the_emotion_and_reports_it(pipeline, backend):
    from speechmesh.pipeline import AnimateRequest

    row = speech_rows()[0]
    audio = (SPEECH / row["file"]).read_bytes()

    def run(**kw):
        return pipeline.run(AnimateRequest(audio, text=row["transcript"], backend=backend, **kw))

    neutral, sad = run(emotion="neutral"), run(emotion="sadness")
    brow = INDEX["browInnerUp"]
    assert sad.weights[:, brow].mean() > neutral.weights[:, brow].mean() + 0.3
    assert sad.metadata["emotion"]["source"] == "request" and sad.metadata["emotion"]["applied_by"] is not None
    assert np.allclose(run(emotion="sadness", emotion_strength=0.0).weights, neutral.weights, atol=1e-6)
    half = run(emotion="sadness", emotion_strength=0.5).weights[:, brow].mean()
    assert neutral.weights[:, brow].mean() < half < sad.weights[:, brow].mean()
    d = sad.duration
    changing = run(emotion=[{"time": 0.0, "emotion": "joy"}, {"time": d, "emotion": "sadness"}])
    first, last = changing.weights[: len(changing.weights) // 4], changing.weights[-len(changing.weights) // 4 :]
    smile = INDEX["mouthSmileLeft"]
    assert first[:, smile].mean() > last[:, smile].mean() + 0.2 and last[:, brow].mean() > first[:, brow].mean() + 0.2
    auto = run()
    assert auto.metadata["emotion"]["source"] == "auto"
    assert all(0 <= k["time"] <= d for k in auto.metadata["emotion"]["track"])


def test_auto_mode_reads_arousal_from_the_voice_and_valence_from_the_words():
    from speechmesh.emotion_auto import emotion_for

    joy, anger, sad, fear = (EMOTIONS.index(n) for n in ("joy", "anger", "sadness", "fear"))
    assert emotion_for(0.6, 0.5).argmax() == joy
    assert emotion_for(0.6, -0.5).argmax() == anger
    assert emotion_for(0.6, -0.5, pitch_led=True).argmax() == fear
    assert emotion_for(-0.6, 0.0).argmax() == sad
    assert not emotion_for(0.05, 0.05).any()  # the dead zone: ordinary speech stays neutral
    assert emotion_for(1.0, 1.0).max() <= 0.8
    assert emotion_for(0.8, 0.0).sum() > emotion_for(-0.8, 0.0).sum()  # calm is shown less than arousal


def test_auto_mode_gives_one_time_code_per_phrase_of_real_speech():
    from speechmesh.emotion_auto import infer_emotion, phrase_spans
    from speechmesh.features import extract_features

    for row in speech_rows()[:3]:
        audio = decode_audio(SPEECH / row["file"])
        f = extract_features(audio, fps=25.0, text=row["transcript"], word_vectors=False)
        track = infer_emotion(audio, f.words, f.phones, f.mel, 25.0)
        spans = phrase_spans(f.words, audio.duration)
        assert len(track.times) == len(spans) and np.all(np.diff(track.times) > 0)
        assert track.values.min() >= 0 and track.values.max() <= 0.8
        silent = infer_emotion(audio, [], [], None)  # no words, no mel: one phrase, voice cues only
        assert len(silent.times) == 1
    assert isinstance(emotion_vector("fear"), np.ndarray) and EmotionTrack.neutral().is_neutral


def test_the_served_model_shows_every_emotion_asked_for_on_real_speech(pipeline):
    """The issue's signature test on a shared clip: each of the ten at 1.0 lifts its signature channels at least 3×
    over neutral, the nearest expression of the table recovers it, and bilabials stay shut."""
    from dataclasses import replace

    from speechmesh.audio import loudness_envelope
    from speechmesh.lipsync_metrics import clip_metrics
    from speechmesh.pipeline import AnimateRequest
    from speechmesh.teacher.expressions import signature_channels

    row = speech_rows()[0]
    prepared = pipeline.prepare(AnimateRequest((SPEECH / row["file"]).read_bytes(), text=row["transcript"]))
    assert pipeline.predictor.n_emotions == N_EMOTIONS, "the bundled model takes the emotion as an input"

    def animate(emotion: str):
        request = replace(prepared.request, emotion=emotion)
        p = replace(prepared, request=request,
                    emotion=pipeline.emotion_of(request, prepared.audio, prepared.features, pipeline.fps))  # fmt: skip
        return pipeline.finish(p, pipeline.infer([p])[0])

    neutral = animate("neutral")
    names = neutral.weight_names
    table = expression_matrix(names)
    unit = table / np.linalg.norm(table, axis=1, keepdims=True)
    f = prepared.features
    loud = loudness_envelope(prepared.audio, pipeline.fps)
    base = clip_metrics(neutral.weights, pipeline.template, f.words, f.phones, loud, pipeline.fps, names)
    for e in EMOTIONS:
        out = animate(e)
        assert out.metadata["emotion"]["applied_by"] == "network"
        sig = signature_channels(e, names)
        assert out.weights[:, sig].mean() >= 3 * neutral.weights[:, sig].mean(), e
        assert EMOTIONS[int(np.argmax(unit @ (out.weights.mean(0) - neutral.weights.mean(0))))] == e
        got = clip_metrics(out.weights, pipeline.template, f.words, f.phones, loud, pipeline.fps, names)
        assert got["bilabial_closure"] == base["bilabial_closure"], e
