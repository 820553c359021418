"""The web demo in a real browser: Debian's headless chromium, driven by playwright-core (tests/web/demo.mjs),
against `speechmesh serve` with the bundled model, on a real clip from ../shared/speech with its transcript.

One browser session (module fixture) uploads the clip, animates, plays, scrubs, downloads npz and loads an avatar;
the tests below check what it reported against the same request answered as JSON weights by the server.
``SPEECHMESH_UPDATE_DOCS=1`` also writes the screenshot to docs/images/web_demo.png.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
from pathlib import Path

import httpx2 as httpx
import numpy as np
import pytest

from speechmesh.exporters.base import clip_keys
from speechmesh.exporters.glb import read_glb, write_glb
from test_server_support import free_port, speech_clips, start_serve

ROOT = Path(__file__).resolve().parents[1]
WEB_SRC = ROOT / "clients" / "web"
WEB_OUT = ROOT / "service" / "speechmesh" / "server" / "web"
SCRIPT = ROOT / "tests" / "web" / "demo.mjs"
DOCS_SHOT = ROOT / "docs" / "images" / "web_demo.png"
CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")
CLIP, TEXT, _ = speech_clips()[0]  # the shortest real clip keeps the software-rendered browser run quick
RENAMED = ("noseSneerLeft", "customSneer")  # the avatar's one non-ARKit target: nothing can drive it

pytestmark = pytest.mark.skipif(
    shutil.which("npm") is None or not Path(CHROMIUM).exists(), reason="needs node/npm and chromium (make deps)"
)


def _stale() -> bool:
    """No build, or sources newer than it (so the browser never tests yesterday's page)."""
    built = WEB_OUT / "index.html"
    if not built.exists():
        return True
    config = [WEB_SRC / n for n in ("index.html", "package-lock.json", "vite.config.ts")]
    sources = config + list((WEB_SRC / "src").iterdir())
    return max(p.stat().st_mtime for p in sources) > built.stat().st_mtime


def build_demo() -> None:
    if not (WEB_SRC / "node_modules" / "playwright-core").exists():
        subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=WEB_SRC, check=True, capture_output=True)
    if _stale():
        subprocess.run(["npm", "run", "build"], cwd=WEB_SRC, check=True, capture_output=True)


def start_server(log_path: Path) -> tuple[subprocess.Popen, str]:
    env = {**os.environ, "SPEECHMESH_WARMUP": "0"}  # the first request warms up instead: a faster start
    try:
        return start_serve(["--port", str(free_port()), "--grpc-port", "0", "--workers", "1", "--prepare-mode",
                            "thread", "--log-format", "text"], log_path, env=env)  # fmt: skip
    except RuntimeError as exc:
        pytest.fail(str(exc))


def avatar_glb(base: str, audio: bytes) -> bytes:
    """The default head as a user's avatar, with one morph target renamed to a name no channel has."""
    response = httpx.post(f"{base}/v1/animate", files={"audio": ("a.wav", audio, "audio/wav")},
                          data={"format": "glb", "content": "weights", "backend": "procedural", "transcribe": "false"},
                          timeout=120)  # fmt: skip
    assert response.status_code == 200, response.text
    doc, binary = read_glb(response.content)
    doc.pop("animations")
    names = doc["meshes"][0]["extras"]["targetNames"]
    names[names.index(RENAMED[0])] = RENAMED[1]
    return write_glb(doc, binary)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The browser's report, the server's JSON answer to the same request, and the artifacts' paths."""
    build_demo()
    tmp = tmp_path_factory.mktemp("web_demo")
    proc, base = start_server(tmp / "server.log")
    try:
        expected = httpx.post(f"{base}/v1/animate", files={"audio": (CLIP.name, CLIP.read_bytes(), "audio/wav")},
                              data={"text": TEXT, "backend": "model", "format": "json"}, timeout=120)  # fmt: skip
        assert expected.status_code == 200, expected.text
        weights = expected.json()
        avatar = tmp / "my_avatar.glb"
        avatar.write_bytes(avatar_glb(base, CLIP.read_bytes()))
        w = np.asarray(weights["weights"])
        jaw = w[:, weights["names"].index("jawOpen")]
        words = weights["words"]
        shot_at = float(np.asarray(weights["times"])[int(np.argmax(jaw))])  # mouth wide open, mid-word
        probes = [words[len(words) // 3]["start"] + 0.04, words[2 * len(words) // 3]["start"] + 0.04]
        args = {"url": f"{base}/", "audio": str(CLIP), "text": TEXT, "probes": probes,
                "screenshot": str(tmp / "web_demo.png"), "screenshotAt": shot_at, "avatar": str(avatar),
                "downloadDir": str(tmp), "notAudio": str(avatar)}  # fmt: skip
        run = subprocess.run(["node", str(SCRIPT), json.dumps(args)], capture_output=True, text=True, timeout=400)
        assert run.returncode == 0, run.stderr[-3000:]
        report = json.loads(run.stdout)
        assert "failure" not in report, report["failure"] + "\n" + (tmp / "server.log").read_text()[-3000:]
        if os.environ.get("SPEECHMESH_UPDATE_DOCS") == "1":
            DOCS_SHOT.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(tmp / "web_demo.png", DOCS_SHOT)
        yield {"report": report, "weights": weights, "tmp": tmp, "base": base}
    finally:
        proc.terminate()
        proc.wait(30)


def poses(weights: dict, ts) -> np.ndarray:
    """The clip's poses (len(ts) × channels) as a LINEAR glTF sampler gives them: frames at their times, held after
    the last."""
    times = np.asarray(weights["times"], dtype=np.float64)
    w = np.asarray(weights["weights"], dtype=np.float64)
    ts = np.clip(np.atleast_1d(np.asarray(ts, dtype=np.float64)), times[0], times[-1])
    hi = np.clip(np.searchsorted(times, ts, side="right"), 1, len(times) - 1)
    alpha = np.clip((ts - times[hi - 1]) / (times[hi] - times[hi - 1]), 0.0, 1.0)[:, None]
    return (1 - alpha) * w[hi - 1] + alpha * w[hi]


def rendered(influences: dict[str, float], names: list[str]) -> np.ndarray:
    return np.array([influences[n] for n in names])


def assert_pose_matches(influences: dict[str, float], weights: dict, t: float, names=None) -> None:
    names = names or weights["names"]
    idx = [weights["names"].index(n) for n in names]
    diffs = np.abs(rendered(influences, names) - poses(weights, t)[0, idx])
    worst = int(np.argmax(diffs))
    assert diffs[worst] < 2e-3, f"at t={t:.3f} {names[worst]} is off the clip by {diffs[worst]:.4f}"


def test_page_loads_and_animates_without_console_errors(demo):
    r = demo["report"]
    before_bad_upload = r["consoleErrors"][: r["consoleErrorsBeforeBadUpload"]]
    assert before_bad_upload == [] and r["pageErrors"] == []
    assert "neutral" in r["styles"]
    assert r["state"]["status"] == "ready" and r["hasMixer"]
    assert r["state"]["duration"] == pytest.approx(demo["weights"]["duration"], abs=1e-4)
    w = demo["weights"]
    keys = clip_keys(w["frame_count"], w["fps"], w["duration"])
    assert r["curves"] == [len(keys.times)] * 3  # jawOpen, mouthClose, browInnerUp, read from the clip's sampler


def test_timeline_shows_the_aligned_words(demo):
    r, words = demo["report"], demo["weights"]["words"]
    assert r["timelineWords"] == [w["word"] for w in words]
    assert r["timelineWords"] == TEXT.split()
    for probe in r["probes"]:
        spoken = [w["word"] for w in words if w["start"] <= probe["currentTime"] < w["end"]]
        assert probe["word"] == (spoken[0] if spoken else None)


def test_scrubbed_pose_follows_audio_time(demo):
    r, weights = demo["report"], demo["weights"]
    a, b = r["probes"]
    for probe in (a, b):
        assert probe["paused"]
        assert probe["currentTime"] == pytest.approx(probe["requested"], abs=1e-3)
        assert probe["posedAt"] == probe["currentTime"]
        assert_pose_matches(probe["influences"], weights, probe["currentTime"])
    moved = max(abs(a["influences"][n] - b["influences"][n]) for n in weights["names"])
    assert moved > 0.02, "the face did not change between two moments of speech"


def test_playing_pose_follows_audio_time(demo):
    """While playing, each frame is posed at the audio's clock as it read it, between two of our read-outs."""
    r, weights = demo["report"], demo["weights"]
    playing = [s for s in r["playing"] if not s["paused"]]
    assert len(playing) >= 2, f"the audio did not play: {r['playing']}"
    times = [s["currentTime"] for s in playing]
    assert times == sorted(times) and times[-1] > times[0]
    for before, s in zip(r["playing"], r["playing"][1:], strict=False):
        assert before["currentTime"] <= s["posedAt"] <= s["currentTime"]
        assert_pose_matches(s["influences"], weights, s["posedAt"])
    jaw = {round(s["influences"]["jawOpen"], 4) for s in playing}
    assert len(jaw) >= 2, "jawOpen did not change while the audio played"


def test_npz_download(demo):
    d = demo["report"]["download"]
    assert d["path"].endswith(".npz") and d["magic"] == "PK"
    with np.load(d["path"]) as npz:
        assert npz["weights"].shape == (demo["weights"]["frame_count"], 52)


def test_own_avatar_is_animated_and_unmatched_names_shown(demo):
    r, weights = demo["report"], demo["weights"]
    avatar = r["avatarState"]["avatar"]
    assert avatar["name"] == "my_avatar.glb"
    assert RENAMED[1] in avatar["unmatched"] and RENAMED[0] in avatar["missing"]
    assert RENAMED[1] in r["avatarReport"]
    for probe in r["avatarProbes"]:
        assert_pose_matches(probe["influences"], weights, probe["currentTime"], names=["jawOpen", "mouthClose",
                                                                                       "browInnerUp"])  # fmt: skip


def test_screenshot_written(demo):
    shot = demo["tmp"] / "web_demo.png"
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 50_000


def test_microphone_recording_is_sent_as_wav_the_server_reads(demo):
    rec = demo["report"]["recording"]
    data = base64.b64decode(rec["base64"])
    assert rec["name"] == "recording.wav" and rec["type"] == "audio/wav"
    assert data[:4] == b"RIFF" and data[8:12] == b"WAVE"
    response = httpx.post(f"{demo['base']}/v1/animate", files={"audio": ("recording.wav", data, "audio/wav")},
                          data={"backend": "procedural", "transcribe": "false", "format": "json"}, timeout=120)  # fmt: skip
    assert response.status_code == 200, response.text
    assert response.json()["duration"] > 0.5  # about the 1.2 s recorded


def test_problem_detail_is_shown(demo):
    r = demo["report"]
    after = r["consoleErrors"][r["consoleErrorsBeforeBadUpload"] :]
    assert all("status of 415" in line for line in after), after  # the browser's own note of the failed request
    assert not r["errorHidden"]
    assert "Unreadable audio (415)" in r["errorShown"] and "not readable audio" in r["errorShown"]


def test_two_styles_mixed_are_sent_as_json_weights(demo):
    mix = demo["report"]["mix"]
    first, second = mix["styles"]
    assert json.loads(mix["style"]) == {first: 0.7, second: 0.3}
    assert mix["status"] == "ready"


def test_emotion_picker_and_intensity_reach_the_server_and_its_report_is_shown(demo):
    r = demo["report"]
    first = r["state"]["emotion"]  # the default: auto, read from the clip, reported by the server
    assert first["source"] == "auto" and first["strength"] == 1.0 and first["track"]
    assert r["emotionReport"].startswith("Emotion (auto, strength 1.00")
    mix = r["mix"]
    assert mix["emotionSent"] == ["joy", "0.6"]
    assert mix["emotion"] == {"source": "request", "strength": 0.6, "track": [{"time": 0.0, "emotion": {"joy": 1.0}}],
                              "applied_by": mix["emotion"]["applied_by"]}  # fmt: skip
    assert mix["emotion"]["applied_by"] in ("network", "rig")
    assert "Emotion (request, strength 0.60" in mix["emotionReport"] and "joy 1.00" in mix["emotionReport"]
