"""The bilabial constraint on the shipped default model, on real speech: lips meet at P, B and M."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from shared_data import SPEECH
from speechmesh.audio import decode_audio
from speechmesh.face.arkit import ARKIT_BLENDSHAPES
from speechmesh.face.default import default_template
from speechmesh.lipsync_metrics import bilabial_closure, lip_gap, speaking_mask
from speechmesh.pipeline import AnimateRequest, Pipeline, PipelineSettings
from speechmesh.teacher.constraints import close_lips_at_bilabials
from speechmesh.words import BILABIALS, Phone


@pytest.fixture(scope="module")
def pipelines() -> tuple[Pipeline, Pipeline]:
    return Pipeline(PipelineSettings()), Pipeline(PipelineSettings(close_bilabials=False))


def speech_with_bilabials() -> list[tuple[Path, str]]:
    with open(SPEECH / "manifest.tsv", newline="") as f:
        rows = list(csv.DictReader(f, delimiter="\t"))
    return [(SPEECH / r["file"], r["transcript"]) for r in rows if any(c in r["transcript"].lower() for c in "pbm")]


def test_served_model_closes_the_lips_where_the_raw_network_does_not(pipelines):
    """The bundled network shuts its own lips at the bilabials now; the constraint is the safety net for a network
    that does not, here the same output with the jaw held open (lips apart everywhere)."""
    served, raw = pipelines
    template = default_template()
    jaw = ARKIT_BLENDSHAPES.index("jawOpen")
    closure = {"served": [], "raw": [], "network": []}
    for path, text in speech_with_bilabials()[:3]:
        audio = decode_audio(path)
        prep = served.prepare(AnimateRequest(audio=audio, text=text))
        phones = prep.features.phones
        assert any(p.phone in BILABIALS for p in phones), path.name
        network = served.infer([prep])[0]
        out = network.copy()
        out[:, jaw] = np.maximum(out[:, jaw], 0.4)  # a network that leaves the lips apart
        a_served = served.finish(prep, out)
        a_raw = raw.finish(prep, out)  # the same network output, without the constraint
        assert a_served.metadata["bilabials_closed"] >= 1
        mask = speaking_mask(prep.features.words, a_served.n_frames, a_served.fps)
        for key, anim in (("served", a_served), ("raw", a_raw), ("network", raw.finish(prep, network))):
            gap = lip_gap(anim.weights, template, anim.weight_names)
            closure[key].append(bilabial_closure(gap, phones, anim.fps, mask))
        # only the lips change: the jaw, the upper face and everything away from a bilabial are the network's
        np.testing.assert_array_equal(a_served.weights[:, jaw], a_raw.weights[:, jaw])
        close = a_served.weights[:, ARKIT_BLENDSHAPES.index("mouthClose")]
        assert np.all(close <= a_served.weights[:, jaw] + 1e-6)  # lips never pushed through each other
        brow = ARKIT_BLENDSHAPES.index("browInnerUp")
        np.testing.assert_array_equal(a_served.weights[:, brow], a_raw.weights[:, brow])
    assert min(closure["served"]) >= 0.8
    assert np.mean(closure["served"]) > np.mean(closure["raw"]) + 0.5
    assert min(closure["network"]) >= 0.8  # and the bundled network, unconstrained, shuts its own


def test_constraint_leaves_other_rigs_and_phone_free_requests_alone():
    w = np.random.default_rng(0).uniform(0, 1, (30, 3)).astype(np.float32)
    phones = [Phone("M", 0.2, 0.3, 0), Phone("AA", 0.3, 0.5, 0)]
    out, n = close_lips_at_bilabials(w, ["a", "b", "c"], phones, 1.2, 25.0)
    assert n == 0 and out is w
    names = list(ARKIT_BLENDSHAPES)
    w = np.zeros((30, len(names)), np.float32)
    w[:, names.index("jawOpen")] = 0.5
    w[:, names.index("mouthFunnel")] = 0.4
    out, n = close_lips_at_bilabials(w, names, phones, 1.2, 25.0)
    assert n == 1
    centre = round(0.25 * 25)
    assert out[centre, names.index("mouthClose")] == pytest.approx(0.5)  # shut over the jaw
    assert out[centre, names.index("mouthFunnel")] == pytest.approx(0.0)
    assert out[20, names.index("mouthClose")] == 0.0 and out[20, names.index("mouthFunnel")] == pytest.approx(0.4)
    out, n = close_lips_at_bilabials(w, names, [], 1.2, 25.0)
    assert n == 0
