"""Live Link Face UDP packets as Unreal receives them, decoded by an independent implementation (PyPI
PyLiveLinkFace 0.1) after a real trip over loopback UDP."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from pylivelinkface import FaceBlendShape, PyLiveLinkFace

from client_live_server import ensure_client_importable

ensure_client_importable()

from speechmesh_client.livelink import (  # noqa: E402
    ARKIT_NAMES,
    VALUE_COUNT,
    LiveLinkSender,
    encode_packet,
    to_live_link_values,
)

ARKIT_CAMEL = [n[0].lower() + n[1:] for n in ARKIT_NAMES]


@pytest.fixture
def receiver():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    yield sock
    sock.close()


def test_the_app_s_order_is_unreal_s():
    assert [m.name for m in FaceBlendShape][:52] == list(ARKIT_NAMES)
    assert len(FaceBlendShape) == VALUE_COUNT == 61


def test_a_frame_arrives_as_live_link_face_sent_it(receiver):
    rng = np.random.default_rng(3)
    weights = rng.uniform(0, 1, 52).astype(np.float32)
    names = ARKIT_CAMEL[::-1]  # the sender maps by name, not by position
    with LiveLinkSender("127.0.0.1", receiver.getsockname()[1], subject="Speaker_1", fps=25.0) as sender:
        sender.send(weights, names)
        data, _ = receiver.recvfrom(2048)
    found, face = PyLiveLinkFace.decode(data)
    assert found and face.name == "Speaker_1" and face.uuid == sender.device_id
    assert face.fps == 25 and face._denominator == 1 and face._version == 6
    for k, name in enumerate(names):
        assert face.get_blendshape(FaceBlendShape[name[0].upper() + name[1:]]) == pytest.approx(weights[k], abs=1e-7)
    assert all(face.get_blendshape(FaceBlendShape[n]) == 0.0 for n in ("HeadYaw", "LeftEyePitch", "RightEyeRoll"))
    seconds_of_day = face._frames / 25.0
    now = time.localtime()
    assert abs(seconds_of_day - (now.tm_hour * 3600 + now.tm_min * 60 + now.tm_sec)) < 5  # the wall clock's timecode


def test_frames_leave_at_their_times(receiver):
    frames = [(i / 25.0, np.full(52, i / 20.0, np.float32)) for i in range(20)]
    with LiveLinkSender("127.0.0.1", receiver.getsockname()[1], fps=25.0) as sender:
        t0 = time.perf_counter()
        sender.play(frames, ARKIT_CAMEL, delay=0.05)
        elapsed = time.perf_counter() - t0
        arrived = [PyLiveLinkFace.decode(receiver.recvfrom(2048)[0])[1] for _ in frames]
    assert [round(f.get_blendshape(FaceBlendShape.JawOpen) * 20) for f in arrived] == list(range(20))  # in order
    assert elapsed >= 0.05 + 19 / 25.0  # paced at the frames' times, not sent in a burst
    assert len(sender.sent_late_s) == 20 and min(sender.sent_late_s) >= 0.0


def test_bad_packets_are_refused():
    with pytest.raises(ValueError, match="61"):
        encode_packet(np.zeros(52), "s", "$" + "0" * 36, 0, 0.0, 25.0)
    with pytest.raises(ValueError, match="UUID"):
        encode_packet(np.zeros(61), "s", "device", 0, 0.0, 25.0)


def test_unknown_channels_are_left_at_zero():
    values = to_live_link_values([0.7, 0.2], ["jawOpen", "someoneElsesShape"])
    assert values[ARKIT_NAMES.index("JawOpen")] == pytest.approx(0.7) and np.count_nonzero(values) == 1


def test_the_client_streams_a_wav_into_live_link(receiver, tmp_path, capsys):
    """`speechmesh-client stream AUDIO --grpc … --livelink …` against a real server: one packet per frame, at the
    frame's pace, carrying the stream's weights."""
    import json
    import threading

    from speechmesh_client.cli import main

    from client_live_server import live_server
    from shared_data import SPEECH

    server = live_server()
    packets: list[tuple[float, bytes]] = []
    done = threading.Event()

    def listen():
        while not done.is_set():
            try:
                data, _ = receiver.recvfrom(2048)
            except TimeoutError:
                continue
            packets.append((time.perf_counter(), data))

    receiver.settimeout(0.2)
    thread = threading.Thread(target=listen, daemon=True)
    thread.start()
    out = tmp_path / "frames.json"
    clip = SPEECH / "cmusphinx_goforward.wav"
    code = main(["stream", str(clip), "--grpc", server.grpc_target, "--livelink",
                 f"127.0.0.1:{receiver.getsockname()[1]}", "--subject", "Speaker_2", "-o", str(out)])  # fmt: skip
    time.sleep(0.3)
    done.set()
    thread.join(timeout=5)
    assert code == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    frames = json.loads(out.read_text())
    assert report["livelink"]["sent"] == len(frames["frames"]) == len(packets) == report["frames"]
    faces = [PyLiveLinkFace.decode(data)[1] for _, data in packets]
    assert {f.name for f in faces} == {"Speaker_2"} and {f.fps for f in faces} == {25}
    jaw = frames["names"].index("jawOpen")
    sent_jaw = [f["weights"][jaw] for f in frames["frames"]]
    np.testing.assert_allclose([f.get_blendshape(FaceBlendShape.JawOpen) for f in faces], sent_jaw, atol=1e-6)
    gaps = np.diff([t for t, _ in packets])
    assert np.median(gaps) == pytest.approx(0.04, abs=0.01)  # paced at 25 fps, not a burst


def test_the_server_forwards_every_stream_to_live_link(receiver):
    """`speechmesh serve --livelink-forward HOST:PORT`: a StreamAnimate's frames reach Unreal too, paced."""
    import threading

    from test_grpc_server import GOFORWARD, grpc_app, pb2_grpc
    from test_grpc_streaming import check_frames, collect, pcm, requests

    audio, rate = pcm(GOFORWARD[0])
    target = f"127.0.0.1:{receiver.getsockname()[1]}"
    arrivals: list = []
    receiver.settimeout(0.2)
    done = threading.Event()

    def listen():  # timestamps as the packets arrive, not when the test gets round to reading them
        while not done.is_set():
            try:
                data, _ = receiver.recvfrom(2048)
            except TimeoutError:
                continue
            arrivals.append((time.perf_counter(), PyLiveLinkFace.decode(data)[1]))

    thread = threading.Thread(target=listen, daemon=True)
    thread.start()
    with grpc_app(max_batch_wait=0.0, livelink_forward=target, livelink_subject="Avatar_7") as (_, channel):
        stream = pb2_grpc.AnimatorStub(channel).StreamAnimate(requests(audio, rate, pace=1.0), timeout=120)
        header, frames, _ = collect(stream)  # a live source: audio at the pace it is spoken
        sent = check_frames(frames, len(frames), header.fps)
        deadline = time.monotonic() + 5
        while len(arrivals) < len(frames) and time.monotonic() < deadline:
            time.sleep(0.05)
    done.set()
    thread.join(timeout=5)
    faces = [f for _, f in arrivals]
    assert {f.name for f in faces} == {"Avatar_7"} and len(faces) == len(frames)
    jaw = list(header.blendshape_names).index("jawOpen")
    np.testing.assert_allclose([f.get_blendshape(FaceBlendShape.JawOpen) for f in faces], sent[:, jaw], atol=1e-6)
    span = arrivals[-1][0] - arrivals[0][0]
    # at the audio's pace, not in one burst (a loaded machine may send a late window's frames together)
    assert span >= 0.8 * (len(frames) - 1) / header.fps


def test_a_bad_forward_target_is_refused_at_start():
    from speechmesh.server.livelink_forward import LiveLinkForwardError, parse_target

    assert parse_target("10.0.0.2:11111") == ("10.0.0.2", 11111) and parse_target("unreal-box") == ("unreal-box", 11111)
    assert parse_target("[::1]:9000") == ("::1", 9000)
    for bad in ("host:port", "host:0", ":11111"):
        with pytest.raises(LiveLinkForwardError, match="HOST:PORT"):
            parse_target(bad)
