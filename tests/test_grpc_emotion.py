"""Emotion over gRPC on real servers and real speech: Animate's every form, StreamAnimate's config and events,
auto mode in a stream, streamed vs offline with an emotion, on a model without the emotion input (the rig draws
it) and one with it (the network does)."""

from __future__ import annotations

import json

import grpc
import numpy as np
import pytest

from speechmesh.emotion import EMOTIONS, EmotionTrack, emotion_vector
from speechmesh.face.arkit import ARKIT_BLENDSHAPES
from speechmesh.stream_emotion import StreamEmotion, step, within
from test_grpc_server import CLIPS, GOFORWARD, array, grpc_app, pb2, pb2_grpc, rpc_error
from test_grpc_streaming import MAX_DIFF, MEAN_DIFF, check_frames, collect, pcm

SMILE = [ARKIT_BLENDSHAPES.index(n) for n in ("mouthSmileLeft", "mouthSmileRight", "cheekSquintLeft",
                                              "cheekSquintRight")]  # fmt: skip
BROW_INNER = ARKIT_BLENDSHAPES.index("browInnerUp")
FPS = 25.0
MEDIUM = next(c for c in CLIPS if 5.0 < c[2] < 6.0)  # 5.3 s: two auto reads in a stream


@pytest.fixture(scope="module")
def stub():
    with grpc_app(max_batch_wait=0.0) as (_, channel):
        yield pb2_grpc.AnimatorStub(channel)


def animate(stub, clip=GOFORWARD, **fields):
    request = pb2.AnimateRequest(audio=clip[0].read_bytes(), content=pb2.CONTENT_WEIGHTS, transcribe=False, **fields)
    r = stub.Animate(request, timeout=60)
    return array(r.weights), r.info


def smile(w: np.ndarray) -> float:
    return float(w[:, SMILE].mean())


def track(info) -> list[dict]:
    return [{"time": round(k.time, 3), "emotion": {n: round(v, 3) for n, v in k.emotion.items()}} for k in info.track]


# --- Animate ------------------------------------------------------------------------------------------------------


def test_each_form_of_emotion_shows_in_the_numbers(stub):
    neutral, info = animate(stub, emotion="neutral")
    assert info.emotion.source == "neutral" and info.emotion.applied_by == ""
    joy, info = animate(stub, emotion="joy")
    assert info.emotion.source == "request" and info.emotion.applied_by == "rig" and info.emotion.strength == 1.0
    assert track(info.emotion) == [{"time": 0.0, "emotion": {"joy": 1.0}}]
    assert smile(joy) > smile(neutral) + 0.1  # AU6+12: cheeks and lip corners up

    mix, info = animate(stub, emotion='{"joy": 0.5, "sadness": 0.5}')
    assert track(info.emotion) == [{"time": 0.0, "emotion": {"joy": 0.5, "sadness": 0.5}}]
    assert smile(neutral) < smile(mix) < smile(joy)
    assert mix[:, BROW_INNER].mean() > neutral[:, BROW_INNER].mean() + 0.05  # sadness: AU1, the inner brow

    half, info = animate(stub, emotion="joy", emotion_strength=0.5)
    assert info.emotion.strength == 0.5 and smile(neutral) < smile(half) < smile(joy)
    none, _ = animate(stub, emotion="joy", emotion_strength=0.0)
    np.testing.assert_array_equal(none, neutral)

    coded = (
        '[{"time": 0.0, "emotion": "neutral"}, {"time": 1.2, "emotion": "neutral"}, {"time": 1.4, "emotion": "joy"}]'
    )
    timed, info = animate(stub, emotion=coded)
    assert [k["time"] for k in track(info.emotion)] == [0.0, 1.2, 1.4]
    before, after = int(1.2 * FPS), int(np.ceil(1.4 * FPS))
    np.testing.assert_array_equal(timed[:before], neutral[:before])  # time codes: nothing before 1.2 s
    np.testing.assert_allclose(timed[after:], joy[after:], atol=1e-6)  # joy in full from 1.4 s


def test_auto_is_the_default_reported_and_can_be_sent_back(stub):
    auto, info = animate(stub)
    again, info2 = animate(stub, emotion="auto")
    np.testing.assert_array_equal(auto, again)
    assert info.emotion.source == "auto" and track(info.emotion) == track(info2.emotion)
    assert any(k.emotion for k in info.emotion.track)  # this read sentence is not neutral to auto mode
    sent, info3 = animate(stub, emotion=json.dumps(track(info.emotion)))
    assert info3.emotion.source == "request"
    np.testing.assert_allclose(sent, auto, atol=2e-3)  # the same emotion (to 3 decimals)


@pytest.mark.parametrize("fields, message", [
    ({"emotion": "rage"}, "unknown emotion 'rage'"),
    ({"emotion": '{"joy": 1.5}'}, "weights must be from 0 to 1"),
    ({"emotion": '{"joy": 0.5'}, "not valid JSON"),
    ({"emotion": '[{"time": 1.0, "emotion": "joy"}, {"time": 0.5, "emotion": "fear"}]'}, "increasing order"),
    ({"emotion": '[{"time": 9.0, "emotion": "joy"}]'}, "past the end of the audio"),
    ({"emotion": "joy", "emotion_strength": 1.5}, "emotion_strength is 1.5"),
])  # fmt: skip
def test_emotion_errors_are_invalid_argument(stub, fields, message):
    error = rpc_error(lambda: animate(stub, **fields))
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT and message in error.details(), error.details()
    assert dict(error.trailing_metadata()).get("speechmesh-kind") == "invalid-emotion"


# --- a stream's track ----------------------------------------------------------------------------------------------


def test_a_step_keeps_the_past_and_then_moves_to_its_mix():
    base = EmotionTrack(np.array([0.0, 2.0]), np.stack([np.zeros(10), emotion_vector("joy")]))
    sad = emotion_vector("sadness")
    out = step(base, 1.0, sad, 0.5)
    early = np.array([0.0, 0.3, 0.7, 1.0])
    np.testing.assert_allclose(out.at(early), base.at(early))  # before the step: as it was
    np.testing.assert_allclose(out.at(np.array([1.5, 3.0])), np.stack([sad, sad]))  # after the move: the mix
    np.testing.assert_allclose(out.at(np.array([1.25]))[0], (base.at(np.array([1.0]))[0] + sad) / 2)
    assert np.all(np.diff(out.times) > 0)
    instant = step(base, 1.0, sad, 0.0)  # a zero transition is a step within a frame, still two time codes
    assert np.all(np.diff(instant.times) > 0) and instant.at(np.array([1.01]))[0][EMOTIONS.index("sadness")] == 1.0


def test_the_reported_track_ends_within_the_audio():
    emotion = StreamEmotion.from_config("neutral", None, FPS)
    emotion.event(2.7, {"joy": 1.0}, 0.5, sent_s=0.0)  # the move would end past the audio's 2.79 s
    info = emotion.info("rig", duration=2.7899)
    assert [k["time"] for k in info["track"]] == [0.0, 2.7, 2.789]
    assert info["track"][-1]["emotion"]["joy"] == pytest.approx(0.178, abs=1e-3)
    cut = within(emotion.track, 2.7899)
    np.testing.assert_allclose(cut.at(np.arange(0, 2.78, 0.04)), emotion.track.at(np.arange(0, 2.78, 0.04)))


def test_auto_reads_the_voice_every_two_seconds_of_audio_and_from_the_first_unsent_frame():
    from speechmesh.stream_emotion import AUTO_EVERY_S

    emotion = StreamEmotion.from_config(None, None, FPS)
    assert emotion.auto and emotion.source == "auto"
    assert not emotion.read_due(AUTO_EVERY_S - 0.01, ended=False)  # nothing read before 2 s of audio arrived
    assert emotion.read_due(AUTO_EVERY_S, ended=False)
    joy = np.zeros(len(EMOTIONS))
    joy[EMOTIONS.index("joy")] = 0.5
    emotion.read(joy, duration=AUTO_EVERY_S, sent_s=1.2)
    np.testing.assert_allclose(emotion.track.at(np.array([1.1]))[0], 0.0)  # frames already sent keep theirs
    assert emotion.track.times[1] == 1.2
    assert not emotion.read_due(2 * AUTO_EVERY_S - 0.01, ended=False) and emotion.read_due(2 * AUTO_EVERY_S, False)
    assert not emotion.read_due(9.0, ended=True)  # not after the end
    assert not StreamEmotion.from_config("joy", None, FPS).read_due(9.0, ended=False)  # not when one was asked for


# --- StreamAnimate ------------------------------------------------------------------------------------------------


def stream(stub, clip=GOFORWARD, events=(), chunk_s: float = 0.02, **config):
    """A stream of the clip; ``events``: (audio seconds at which to send it, EmotionEvent fields)."""
    audio, rate = pcm(clip[0])

    def messages():
        yield pb2.StreamAnimateRequest(config=pb2.StreamConfig(sample_rate=rate, encoding=pb2.AUDIO_ENCODING_PCM16,
                                                               **config))  # fmt: skip
        pending = list(events)
        step = int(chunk_s * rate) * 2
        for i in range(0, len(audio), step):
            while pending and pending[0][0] <= i / 2 / rate:
                yield pb2.StreamAnimateRequest(emotion=pb2.EmotionEvent(**pending.pop(0)[1]))
            yield pb2.StreamAnimateRequest(audio=pb2.AudioChunk(data=audio[i : i + step]))
        yield pb2.StreamAnimateRequest(end=pb2.EndOfStream())

    header, frames, status = collect(stub.StreamAnimate(messages(), timeout=60))
    return check_frames(frames, status.frame_count, header.fps), status


def close_to(got: np.ndarray, expected: np.ndarray) -> None:
    diff = np.abs(got - expected)
    assert diff.max() <= MAX_DIFF and diff.mean() <= MEAN_DIFF, (diff.max(), diff.mean())


def test_a_stream_s_config_emotion_matches_offline(stub):
    neutral, _ = stream(stub, emotion="neutral")
    joy, status = stream(stub, emotion="joy", emotion_strength=0.8)
    assert status.emotion.source == "request" and status.emotion.strength == pytest.approx(0.8)
    assert track(status.emotion) == [{"time": 0.0, "emotion": {"joy": 1.0}}]
    offline, _ = animate(stub, emotion="joy", emotion_strength=0.8)
    close_to(joy, offline)
    assert smile(joy) > smile(neutral) + 0.1


def test_an_emotion_event_mid_stream_changes_the_frames_from_its_time_on(stub):
    neutral, _ = stream(stub, emotion="neutral")
    event = {"time": 1.6, "emotion": {"joy": 1.0}, "transition_seconds": 0.2}
    got, status = stream(stub, events=[(0.8, event)], emotion="neutral")  # sent while the audio is at 0.8 s
    assert [k["time"] for k in track(status.emotion)] == [0.0, 1.6, 1.8]
    assert status.emotion.source == "request" and not any("came after" in n for n in status.notes)
    before, after = int(1.6 * FPS), int(np.ceil(1.8 * FPS))
    close_to(got[:before], neutral[:before])
    assert abs(smile(got[:before]) - smile(neutral[:before])) < 0.005
    assert smile(got[after:]) > smile(neutral[after:]) + 0.1
    offline, _ = animate(stub, emotion=json.dumps(track(status.emotion)))  # the reported track, offline
    close_to(got, offline)


def test_an_event_already_past_applies_from_the_first_unsent_frame(stub):
    late = {"time": 0.1, "emotion": {"sadness": 1.0}}
    got, status = stream(stub, events=[(2.5, late)], emotion="neutral")
    notes = [n for n in status.notes if "came after" in n]
    assert len(notes) == 1 and "0.100 s" in notes[0]
    start = track(status.emotion)[1]["time"]
    assert start > 0.1 and [k["emotion"] for k in track(status.emotion)] == [{}, {}, {"sadness": 1.0}]
    offline, _ = animate(stub, emotion=json.dumps(track(status.emotion)))
    close_to(got, offline)


def test_an_event_past_the_audio_s_end_is_reported_within_it(stub):
    got, status = stream(stub, events=[(0.0, {"time": 2.7, "emotion": {"anger": 1.0}, "transition_seconds": 1.0}),
                                       (1.0, {"time": 9.0, "emotion": {"joy": 1.0}})], emotion="neutral")  # fmt: skip
    keys = track(status.emotion)
    assert keys[-1]["time"] <= GOFORWARD[2] and keys[-1]["emotion"]["anger"] < 1.0  # cut where the audio ended
    offline, _ = animate(stub, emotion=json.dumps(keys))  # and accepted offline for the same audio
    close_to(got, offline)


def test_auto_in_a_stream_reads_the_voice_as_it_goes(stub):
    got, status = stream(stub, clip=MEDIUM)  # the default: auto
    assert status.emotion.source == "auto"
    keys = track(status.emotion)
    assert keys[0] == {"time": 0.0, "emotion": {}} and any(k["emotion"] for k in keys[1:])  # neutral, then reads
    # When a read lands depends on how far the server had got (the test sends audio faster than real time), so
    # the 2 s rule is tested on StreamEmotion itself (above); here the reads lie in order inside the audio.
    assert all(0.0 < a["time"] < b["time"] <= MEDIUM[2] for a, b in zip(keys[1:], keys[2:], strict=False))
    offline, _ = animate(stub, clip=MEDIUM, emotion=json.dumps(keys))
    close_to(got, offline)


@pytest.mark.parametrize("events, config, message", [
    ([{"time": 1.0, "emotion": {"joy": 1.0}}, {"time": 0.5, "emotion": {"fear": 1.0}}], {}, "increasing time"),
    ([{"time": 1.0, "emotion": {"rage": 1.0}}], {}, "unknown emotion 'rage'"),
    ([{"time": -1.0, "emotion": {"joy": 1.0}}], {}, "seconds ≥ 0"),
    ([{"time": 1.0, "emotion": {"joy": 2.0}}], {}, "weights must be from 0 to 1"),
    ([{"time": 1.0, "emotion": {"joy": 1.0}, "transition_seconds": 20.0}], {}, "transition_seconds is 20"),
    ([], {"emotion": "rage"}, "unknown emotion"),
    ([], {"emotion": "joy", "emotion_strength": -0.5}, "emotion_strength is -0.5"),
])  # fmt: skip
def test_bad_stream_emotions_are_invalid_argument(stub, events, config, message):
    error = rpc_error(lambda: stream(stub, events=[(0.0, e) for e in events], **config))
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT and message in error.details(), error.details()
    again, _ = stream(stub, emotion="neutral")  # the server keeps serving
    assert len(again)


def test_procedural_streams_draw_the_emotion_as_offline(stub):
    event = {"time": 1.2, "emotion": {"anger": 1.0}}
    got, status = stream(stub, events=[(0.4, event)], emotion="joy", backend=pb2.BACKEND_PROCEDURAL)
    assert status.emotion.applied_by == "rig"
    offline, _ = animate(stub, emotion=json.dumps(track(status.emotion)), backend=pb2.BACKEND_PROCEDURAL)
    assert np.abs(got - offline).mean() < 0.02  # the rig streams with its own windows (test_grpc_streaming)
    neutral, _ = stream(stub, emotion="neutral", backend=pb2.BACKEND_PROCEDURAL)
    assert smile(got[: int(1.2 * FPS)]) > smile(neutral[: int(1.2 * FPS)]) + 0.1


# --- a model with the emotion input -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def emotional_stub(tmp_path_factory):
    from test_server_support import make_model_dir

    model = make_model_dir(tmp_path_factory.mktemp("emotional") / "model", n_emotions=10)
    with grpc_app(model_dir=model, max_batch_wait=0.0) as (_, channel):
        yield pb2_grpc.AnimatorStub(channel)


def test_a_network_with_the_emotion_input_takes_it_offline_and_streamed(emotional_stub):
    neutral, _ = animate(emotional_stub, emotion="neutral")
    joy, info = animate(emotional_stub, emotion="joy")
    assert info.emotion.applied_by == "network"
    assert np.abs(joy - neutral).mean() > 0.02  # the input reaches the output
    event = {"time": 1.0, "emotion": {"fear": 0.7}}
    got, status = stream(emotional_stub, events=[(0.5, event)], emotion="joy")
    assert status.emotion.applied_by == "network"
    offline, _ = animate(emotional_stub, emotion=json.dumps(track(status.emotion)))
    close_to(got, offline)
