"""StreamAnimate on a real server with real clips: pacing, streamed vs offline, words, config errors; and the
incremental front end against the offline one."""

from __future__ import annotations

import io
import time

import grpc
import librosa
import numpy as np
import pytest
import soundfile as sf

from speechmesh.audio import decode_audio, mel_features
from speechmesh.streaming import PcmDecoder, StreamFormat, StreamingMel, WordTrack
from speechmesh.text_features import text_frame_features
from speechmesh.words import Word
from test_grpc_server import CLIPS, GOFORWARD, SHORT, array, grpc_app, pb2, pb2_grpc, rpc_error

# Streamed frames may differ from the offline result only through what a window cannot see (docs/streaming.md).
# In weight units (0..1): measured on this model with the default 0.3 s lookahead, max ≈ 0.009 and mean ≈ 0.0005;
# the bounds leave room for other clips and models while staying far below a visible change (≈ 0.05 of a weight
# for a brief moment; the mean bound is 10× below that).
MAX_DIFF, MEAN_DIFF = 0.05, 0.005


@pytest.fixture(scope="module")
def stub():
    with grpc_app(max_batch_wait=0.0) as (_, channel):
        yield pb2_grpc.AnimatorStub(channel)


def pcm(path) -> tuple[bytes, int]:
    data, rate = sf.read(str(path), dtype="int16")
    return data.tobytes(), rate


def requests(audio: bytes, rate: int, chunk_s: float = 0.02, pace: float = 0.0, events=(), **config):
    # neutral unless asked: these tests compare the speech; auto mode reads a stream's voice as it goes, not as
    # offline does, and its parity (the stream's reads sent offline as time codes) is in test_grpc_emotion.py
    config.setdefault("emotion", "neutral")
    yield pb2.StreamAnimateRequest(config=pb2.StreamConfig(sample_rate=rate, encoding=pb2.AUDIO_ENCODING_PCM16,
                                                           **config))  # fmt: skip
    step = max(2, int(chunk_s * rate) * 2)
    for i in range(0, len(audio), step):
        t = i / 2 / rate
        for at, words in events:  # word events when their time has come, as a TTS engine emits them
            if at <= t < at + chunk_s:
                yield pb2.StreamAnimateRequest(words=pb2.WordEvent(words=[pb2.Word(**w) for w in words]))
        yield pb2.StreamAnimateRequest(audio=pb2.AudioChunk(data=audio[i : i + step]))
        if pace:
            time.sleep(step / 2 / rate / pace)
    yield pb2.StreamAnimateRequest(end=pb2.EndOfStream())


def collect(responses):
    header, frames, status = None, [], None
    for r in responses:
        kind = r.WhichOneof("message")
        if kind == "header":
            assert header is None and not frames
            header = r.header
        elif kind == "frames":
            assert header is not None and status is None
            frames.extend(r.frames.frames)
        else:
            status = r.status
    return header, frames, status


def offline(stub, clip, **fields):
    """Animate the whole clip at once; without words, from the audio alone (a stream never transcribes); neutral
    unless asked, as ``requests``."""
    fields.setdefault("emotion", "neutral")
    request = pb2.AnimateRequest(audio=clip[0].read_bytes(), content=pb2.CONTENT_WEIGHTS, transcribe=False, **fields)
    r = stub.Animate(request, timeout=60)
    return array(r.weights), r


def check_frames(frames, n: int, fps: float) -> np.ndarray:
    assert [f.index for f in frames] == list(range(n))
    assert all(abs(f.time - f.index / fps) < 1e-9 for f in frames)
    return np.array([f.weights for f in frames], np.float32)


# --- the incremental front end is the offline one -----------------------------------------------------------------


def test_streaming_mel_equals_offline_on_any_chunking():
    path = GOFORWARD[0]
    audio = decode_audio(path)
    expected = mel_features(audio, 25.0)
    data, rate = pcm(path)
    mel, dec = StreamingMel(), PcmDecoder(StreamFormat(rate, "pcm16", 1))
    rng = np.random.default_rng(0)
    i, seen = 0, {}
    while i < len(data):
        n = int(rng.integers(1, 4000))
        mel.push(dec.decode(data[i : i + n]))
        i += n
        done = mel.complete_frames(25.0)
        if done:
            seen[done] = mel.frames(0, done, 25.0, gain=1.0)  # what was final then must never change
    mel.push(dec.decode(b"", last=True), last=True)
    assert mel.complete_frames(25.0) == len(expected)
    np.testing.assert_allclose(mel.frames(0, len(expected), 25.0), expected, atol=2e-3)
    final = mel.frames(0, len(expected), 25.0, gain=1.0)
    for n, early in seen.items():
        np.testing.assert_allclose(early, final[:n], atol=1e-4)


def test_streaming_resampled_stereo_float32_matches_decode(tmp_path):
    """48 kHz stereo float32 in, as decode_audio would read the same samples from a file."""
    mono, _ = sf.read(str(SHORT[0]), dtype="float32")
    up = librosa.resample(mono, orig_sr=16000, target_sr=48000)
    stereo = np.stack([up, 0.5 * up], axis=1).astype(np.float32)
    sf.write(tmp_path / "s.wav", stereo, 48000, subtype="FLOAT")
    expected = mel_features(decode_audio(tmp_path / "s.wav"), 25.0)
    dec = PcmDecoder(StreamFormat(48000, "float32", 2))
    data = stereo.astype("<f4").tobytes()
    mel = StreamingMel()
    for i in range(0, len(data), 3000):
        mel.push(dec.decode(data[i : i + 3000]))
    mel.push(dec.decode(b"", last=True), last=True)
    got = mel.frames(0, mel.complete_frames(25.0), 25.0)
    assert got.shape == expected.shape
    assert np.abs(got - expected).mean() < 0.05  # dB; only the resampler's streaming edges differ


def test_windows_run_every_hop_and_cover_the_stream_once():
    """The first window runs as soon as a frame is final, then one per ``min_hop`` of new final frames (what sets
    a stream's model cost), each re-reading ``left_context``; together they emit every frame once, in order."""
    from speechmesh.streaming import StreamParams, StreamState

    audio = decode_audio(GOFORWARD[0]).samples
    params = StreamParams(25.0, 0.3)
    state = StreamState(params, WordTrack(25.0, None, 0, vectors=False), "model")
    windows = []
    for i in range(0, len(audio), 320):  # 20 ms chunks
        state.push_audio(audio[i : i + 320])
        assert state.due() == (state.final_frames() - state.emitted >= (1 if not windows else 4))
        if (win := state.next_window()) is not None:
            windows.append(win)
            state.accept(win, np.zeros((win.stop - win.start, 1), np.float32))
    state.end(np.zeros(0, np.float32))
    while (win := state.next_window()) is not None:
        windows.append(win)
        state.accept(win, np.zeros((win.stop - win.start, 1), np.float32))
    assert windows[0].emit_from == 0 and windows[0].emit_to == 1  # the first frame at once
    assert all(w.emit_to - w.emit_from == 4 for w in windows[1:-1])  # then 160 ms of frames per window
    assert [w.emit_from for w in windows[1:]] == [w.emit_to for w in windows[:-1]]
    assert windows[-1].emit_to == state.total_frames
    assert all(w.start == max(0, w.emit_from - 15) for w in windows)  # 0.6 s of left context
    assert all(w.mel.shape == (w.stop - w.start, 128) for w in windows)


def test_word_track_equals_offline_text_features():
    words = [Word("go", 0.45, 0.8), Word("forward", 0.8, 1.5), Word("ten", 1.6, 1.9), Word("meters", 1.9, 2.6)]
    expected = text_frame_features(words, 70, 25.0)
    track = WordTrack(25.0, None, expected.shape[1])
    track.add(words)
    for a, b in [(0, 70), (10, 30), (40, 70), (55, 62)]:
        np.testing.assert_allclose(track.frames(a, b, 70), expected[a:b], atol=1e-6)
    assert track.text_runs == 1  # one text-model run for the word list, not one per window


# --- streams on the server ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("pace", [0.0, 1.0], ids=["as-fast-as-possible", "real-time"])
def test_stream_matches_offline(stub, pace):
    clip = SHORT if pace else GOFORWARD
    audio, rate = pcm(clip[0])
    expected, _ = offline(stub, clip)
    header, frames, status = collect(stub.StreamAnimate(requests(audio, rate, pace=pace), timeout=60))
    assert header.fps == 25.0 and len(header.blendshape_names) == 52 and header.lookahead_seconds == pytest.approx(0.3)
    assert header.model_id == "server-test" and header.backend == "model" and header.template_id
    got = check_frames(frames, len(expected), header.fps)
    diff = np.abs(got - expected)
    assert diff.max() <= MAX_DIFF and diff.mean() <= MEAN_DIFF, (diff.max(), diff.mean())
    assert status.frame_count == len(expected) and status.audio_seconds == pytest.approx(clip[2], abs=1e-3)
    assert status.windows >= (3 if pace else 1) and status.processing_seconds > 0
    assert status.first_frame_latency > 0 and any("audio alone" in n for n in status.notes)
    if pace:  # at real-time pace, the first frame waits for its own 40 ms and the lookahead
        assert status.first_frame_latency >= 0.3


def test_longer_lookahead_is_closer_to_offline(stub):
    audio, rate = pcm(GOFORWARD[0])
    expected, _ = offline(stub, GOFORWARD)
    diffs = []
    for lookahead in (0.04, 1.5):
        _, frames, _ = collect(stub.StreamAnimate(requests(audio, rate, lookahead_seconds=lookahead), timeout=60))
        diffs.append(np.abs(check_frames(frames, len(expected), 25.0) - expected).mean())
    assert diffs[1] < diffs[0]


def test_words_from_config_and_from_events(stub):
    path, _, _ = GOFORWARD
    words = [{"word": "go", "start": 0.45, "end": 0.8}, {"word": "forward", "start": 0.8, "end": 1.5},
             {"word": "ten", "start": 1.6, "end": 1.9}, {"word": "meters", "start": 1.9, "end": 2.6}]  # fmt: skip
    audio, rate = pcm(path)
    expected, info = offline(stub, GOFORWARD, words=[pb2.Word(**w) for w in words])
    audio_only, _ = offline(stub, GOFORWARD)
    _, frames, status = collect(stub.StreamAnimate(requests(audio, rate, words=[pb2.Word(**w) for w in words]),
                                                   timeout=60))  # fmt: skip
    got = check_frames(frames, len(expected), 25.0)
    assert np.abs(got - expected).mean() <= MEAN_DIFF
    assert np.abs(got - expected).mean() < np.abs(got - audio_only).mean()  # the text branch is used
    assert [w.word for w in status.words] == [w["word"] for w in words]
    events = [(0.2, words[:2]), (1.2, words[2:])]  # each sent ahead of its audio, as TTS engines do
    _, frames, status = collect(stub.StreamAnimate(requests(audio, rate, events=events), timeout=60))
    got = check_frames(frames, len(expected), 25.0)
    assert np.abs(got - expected).mean() <= MEAN_DIFF
    assert [w.word for w in status.words] == [w["word"] for w in words]


def test_streamed_lips_close_at_the_bilabials_of_known_words():
    """As offline, the lips shut over P, B and M: here from the dictionary phones of the words the stream was told.

    The bundled model, whose jaw opens on speech (the test model's random output is mostly clipped to 0)."""
    from speechmesh.face.arkit import ARKIT_BLENDSHAPES
    from speechmesh.streaming import dictionary_phones

    path, _, _ = GOFORWARD
    words = [{"word": "go", "start": 0.45, "end": 0.8}, {"word": "forward", "start": 0.8, "end": 1.5},
             {"word": "ten", "start": 1.6, "end": 1.9}, {"word": "meters", "start": 1.9, "end": 2.6}]  # fmt: skip
    audio, rate = pcm(path)
    jaw, close = ARKIT_BLENDSHAPES.index("jawOpen"), ARKIT_BLENDSHAPES.index("mouthClose")
    m = next(p for p in dictionary_phones([Word(**w) for w in words]) if p.phone == "M")
    centre = int((m.start + m.end) / 2 * 25.0)  # the frame whose interval holds the phone's centre
    with grpc_app(model_dir=None, max_batch_wait=0.0) as (_, channel):
        stub = pb2_grpc.AnimatorStub(channel)
        _, frames, _ = collect(stub.StreamAnimate(requests(audio, rate, words=[pb2.Word(**w) for w in words]),
                                                  timeout=60))  # fmt: skip
        got = check_frames(frames, len(frames), 25.0)
        _, frames, _ = collect(stub.StreamAnimate(requests(audio, rate), timeout=60))  # no words: no phones
        plain = check_frames(frames, len(frames), 25.0)
    assert got[centre, jaw] > 0.01
    assert got[centre, close] == pytest.approx(got[centre, jaw], abs=1e-6)  # shut over the jaw
    assert np.all(got[:, close] <= got[:, jaw] + 1e-6)
    assert plain[centre, close] < plain[centre, jaw] - 1e-3  # the network alone leaves them apart


def test_transcript_only_is_aligned_at_the_end(stub):
    path, text, _ = SHORT
    audio, rate = pcm(path)
    _, frames, status = collect(stub.StreamAnimate(requests(audio, rate, text=text), timeout=60))
    assert len(frames) == round(SHORT[2] * 25)
    assert [w.word for w in status.words] == text.split()
    assert any("aligned once the audio ended" in n for n in status.notes)


def test_procedural_and_offsets_streams(stub):
    audio, rate = pcm(GOFORWARD[0])
    expected, _ = offline(stub, GOFORWARD, backend=pb2.BACKEND_PROCEDURAL)
    header, frames, _ = collect(stub.StreamAnimate(requests(audio, rate, backend=pb2.BACKEND_PROCEDURAL),
                                                   timeout=60))  # fmt: skip
    got = check_frames(frames, len(expected), header.fps)
    assert header.model_id == "procedural" and got.min() >= 0 and got.max() <= 1
    assert np.abs(got - expected).mean() < 0.02  # the rig's windows see less context than the whole clip
    header, frames, _ = collect(stub.StreamAnimate(requests(audio[: 2 * rate], rate, content=pb2.CONTENT_OFFSETS),
                                                   timeout=60))  # fmt: skip
    assert header.vertex_count > 0 and not header.blendshape_names
    assert len(frames) == 25 and all(len(f.offsets) == 3 * header.vertex_count and not f.weights for f in frames)


# --- config and protocol errors ----------------------------------------------------------------------------------


def _stream_error(stub, messages) -> grpc.RpcError:
    return rpc_error(lambda: collect(stub.StreamAnimate(iter(messages), timeout=30)))


def _config(**fields):
    fields.setdefault("sample_rate", 16000)
    return pb2.StreamAnimateRequest(config=pb2.StreamConfig(**fields))


CHUNK = pb2.StreamAnimateRequest(audio=pb2.AudioChunk(data=pcm(SHORT[0])[0]))
END = pb2.StreamAnimateRequest(end=pb2.EndOfStream())


@pytest.mark.parametrize("messages, message", [
    ([_config(sample_rate=4000), CHUNK, END], "sample_rate 4000 Hz is not supported; send audio at 8000 to 192000"),
    ([_config(encoding=7), CHUNK, END], "send PCM16 or FLOAT32"),
    ([_config(channels=3), CHUNK, END], "send mono or stereo"),
    ([_config(content=pb2.CONTENT_ALL), CHUNK, END], "CONTENT_ALL is for Animate"),
    ([_config(lookahead_seconds=9), CHUNK, END], "lookahead_seconds 9.0 is out of range"),
    ([_config(style=pb2.Style(name="grumpy")), CHUNK, END], "unknown style 'grumpy'"),
    ([_config(words=[pb2.Word(word="go", start=1.0, end=0.5)]), CHUNK, END], "words[0]"),
    ([CHUNK, END], "the first message must be a StreamConfig, got audio"),
    ([], "the stream closed before its config"),
    ([_config(), _config(), CHUNK, END], "StreamConfig comes once"),
    ([_config(), pb2.StreamAnimateRequest(), END], "an empty StreamAnimateRequest"),
    ([_config(), pb2.StreamAnimateRequest(audio=pb2.AudioChunk(data=b"\x00" * 800)), END], "send at least 0.1 s"),
    ([_config(), pb2.StreamAnimateRequest(audio=pb2.AudioChunk(data=b"\x00" * 3201)), END], "stray bytes"),
])  # fmt: skip
def test_stream_config_errors(stub, messages, message):
    err = _stream_error(stub, messages)
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT, err.details()
    assert message in err.details()


def test_stream_after_errors_still_serves(stub):
    audio, rate = pcm(CLIPS[0][0])
    _, frames, status = collect(stub.StreamAnimate(requests(audio, rate, chunk_s=0.5), timeout=60))
    assert status.frame_count == len(frames) == round(CLIPS[0][2] * 25)


# The shipped model against itself, streamed and whole: its BiLSTMs lean on audio beyond the 0.3 s lookahead more
# than the untrained model does, and words change what a window sees, so its bounds are measured, not borrowed
# (benchmarks/streaming_offline.py reports the numbers; docs/streaming.md explains where they come from). Where a
# window's edges fall depends on when the audio arrives, so the largest difference varies from run to run: 0.08 to
# 0.13 over repeated runs of these two clips on a loaded machine; the mean stays at 0.002 to 0.005.
BUNDLED_MAX_DIFF, BUNDLED_MEAN_DIFF = 0.25, 0.01


@pytest.fixture(scope="module")
def bundled():
    from speechmesh.pipeline import DEFAULT_MODEL_DIR

    with grpc_app(model_dir=DEFAULT_MODEL_DIR, max_batch_wait=0.0) as (client, channel):
        yield client, pb2_grpc.AnimatorStub(channel)


@pytest.fixture(scope="module")
def bundled_stub(bundled):
    return bundled[1]


def test_the_bundled_model_answers_rest_and_grpc_alike(bundled):
    """The shipped model, its style and its lip constraint give the same bytes over both front ends."""
    client, stub = bundled
    path, text, _ = GOFORWARD
    style = client.get("/v1/model").json()["styles"][-1]
    r = stub.Animate(pb2.AnimateRequest(audio=path.read_bytes(), text=text, style=pb2.Style(name=style),
                                        content=pb2.CONTENT_WEIGHTS), timeout=120)  # fmt: skip
    rest = client.post("/v1/animate", files={"audio": (path.name, path.read_bytes(), "audio/wav")},
                       data={"text": text, "style": style, "format": "npy", "content": "weights"})  # fmt: skip
    assert rest.status_code == 200, rest.text
    np.testing.assert_array_equal(array(r.weights), np.load(io.BytesIO(rest.content)))
    assert r.info.model_id == rest.headers["X-Model"] and r.info.model_id.startswith("speechmesh-default")
    assert r.info.bilabials_closed == int(rest.headers["X-Bilabials-Closed"])


@pytest.mark.parametrize("clip", [SHORT, GOFORWARD], ids=["short", "goforward"])
def test_the_bundled_model_streams_what_it_animates_whole(bundled_stub, clip):
    audio, rate = pcm(clip[0])
    expected, info = offline(bundled_stub, clip)
    header, frames, status = collect(bundled_stub.StreamAnimate(requests(audio, rate), timeout=120))
    assert header.model_id == info.info.model_id and header.model_id.startswith("speechmesh-default")
    got = check_frames(frames, len(expected), header.fps)
    diff = np.abs(got - expected)
    print(f"bundled {clip[0].name}: max {diff.max():.4f} mean {diff.mean():.5f}")
    assert diff.max() <= BUNDLED_MAX_DIFF and diff.mean() <= BUNDLED_MEAN_DIFF, (diff.max(), diff.mean())
    jaw = list(header.blendshape_names).index("jawOpen")
    assert np.corrcoef(got[:, jaw], expected[:, jaw])[0, 1] > 0.9  # the same mouth, not merely a small error
