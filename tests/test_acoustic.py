"""The numpy acoustic model: the front end matches pocketsphinx's own, the model files read right, and the
senone scores are the mixtures they claim to be."""

from __future__ import annotations

import ctypes
import json
from pathlib import Path

import numpy as np
import pytest

from shared_data import SPEECH
from speechmesh import acoustic
from speechmesh.alignment import _pcm16
from speechmesh.audio import decode_audio


def _pocketsphinx_cepstra(samples: np.ndarray, remove_noise: bool) -> np.ndarray:
    """pocketsphinx's own front end (``fe_process_utt`` of the library inside its wheel) with the model's
    feat.params: the reference the numpy front end is held to."""
    import pocketsphinx

    lib = ctypes.CDLL(str(next(Path(pocketsphinx.__file__).parent.glob("_pocketsphinx*.so"))))
    lib.ps_config_parse_json.restype = ctypes.c_void_p
    lib.ps_config_parse_json.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
    lib.fe_init_auto_r.restype = ctypes.c_void_p
    lib.fe_init_auto_r.argtypes = [ctypes.c_void_p]
    cep = ctypes.POINTER(ctypes.POINTER(ctypes.c_float))
    lib.fe_process_utt.argtypes = [
        ctypes.c_void_p, ctypes.POINTER(ctypes.c_int16), ctypes.c_size_t, ctypes.POINTER(cep),
        ctypes.POINTER(ctypes.c_int32),
    ]  # fmt: skip
    params = {
        "lowerf": 130,
        "upperf": 6800,
        "nfilt": 25,
        "transform": "dct",
        "lifter": 22,
        "remove_noise": remove_noise,
    }
    fe = lib.fe_init_auto_r(lib.ps_config_parse_json(None, json.dumps(params).encode()))
    pcm = np.ascontiguousarray(samples, np.int16)
    out, n = cep(), ctypes.c_int32()
    assert lib.fe_process_utt(fe, pcm.ctypes.data_as(ctypes.POINTER(ctypes.c_int16)), len(pcm), out, n) >= 0
    return np.ctypeslib.as_array(out[0], (n.value, acoustic.N_CEPSTRA)).copy()


@pytest.mark.parametrize("file", ["cmusphinx_goforward.wav", "librivox_sense_sensibility_0870.wav"])
@pytest.mark.parametrize("remove_noise", [True, False])
def test_cepstra_match_pocketsphinxs_front_end(file, remove_noise):
    samples = _pcm16(decode_audio(SPEECH / file))
    want = _pocketsphinx_cepstra(samples, remove_noise)
    got = acoustic.mfcc(samples, remove_noise=remove_noise)
    # fe_process_utt leaves out the last, zero-padded frame that a decoder's end of utterance adds
    assert len(got) == acoustic.n_frames(len(samples)) == len(want) + 1
    np.testing.assert_allclose(got[: len(want)], want, atol=1e-3)


def test_the_noise_tracker_solves_its_recursion_exactly():
    rng = np.random.default_rng(0)
    x = np.exp(rng.normal(10, 2, (900, 25))) * (1 + np.sin(np.arange(900) / 30.0))[:, None]
    start = x[0] / 20
    want = np.empty_like(x)
    y = start
    for t in range(len(x)):
        y = np.where(x[t] >= y, y + 0.005 * (x[t] - y), y + 0.5 * (x[t] - y))
        want[t] = y
    np.testing.assert_allclose(acoustic._track(x, start), want, rtol=1e-9)


def test_features_are_batch_normalised_cepstra_and_their_deltas():
    rng = np.random.default_rng(1)
    c = rng.normal(0, 1, (50, 13)) + 5.0
    f = acoustic.features(c)
    assert f.shape == (50, 39)
    np.testing.assert_allclose(f[:, :13].mean(axis=0), 0, atol=1e-12)
    cm = c - c.mean(axis=0)
    np.testing.assert_allclose(f[10, 13:26], cm[12] - cm[8])
    np.testing.assert_allclose(f[10, 26:], (cm[13] - cm[9]) - (cm[11] - cm[7]))
    np.testing.assert_allclose(f[0, 13:26], cm[2] - cm[0])  # the edge repeats the first frame


def test_the_model_files_read_as_pocketsphinxs_en_us_model():
    model = acoustic.default_model()
    mdef = model.mdef
    assert len(mdef.ciphones) == 42 and mdef.ciphones[mdef.silence] == "SIL" and mdef.n_senones == 5126
    assert (model.n_codebooks, model.n_streams, model.n_densities, model.dims) == (42, 3, 128, 13)
    # mixture weights of every senone sum to about one in each stream (8-bit quantisation drops the smallest)
    sums = np.exp(model.log_mixw.astype(np.float64)).sum(axis=1)
    assert sums.min() > 0.85 and sums.max() <= 1.0001
    # transition rows are probabilities, left to right, no skips
    p = np.exp(model.log_tmat)
    np.testing.assert_allclose(p.sum(axis=2), 1.0, atol=1e-9)
    assert (p[:, 0, 2:] == 0).all() and (p[:, 1, 0] == 0).all()
    ci = {name: i for i, name in enumerate(mdef.ciphones)}
    tri = mdef.triphone(ci["AH"], ci["HH"], ci["L"], "i")
    assert tri >= len(mdef.ciphones) and mdef.base[tri] == ci["AH"]
    # a context the model never saw backs off to the CI phone rather than failing
    assert mdef.triphone(ci["SIL"], ci["AH"], ci["L"], "i") == ci["SIL"]


def test_senone_scores_are_the_top_n_mixture_logs():
    model = acoustic.default_model()
    rng = np.random.default_rng(2)
    feats = acoustic.features(acoustic.mfcc(_pcm16(decode_audio(SPEECH / "cmusphinx_goforward.wav"))))[:40]
    senones = rng.choice(model.mdef.n_senones, 12, replace=False)
    got = model.senone_scores(feats, senones, topn=128)
    # direct: log sum_k w_k N(x; mu_k, var_k) per stream, summed
    folder = acoustic.model_dir() / "en-us"
    means = acoustic._gaussians(folder / "means").astype(np.float64)
    var = np.maximum(acoustic._gaussians(folder / "variances").astype(np.float64), acoustic.VARIANCE_FLOOR)
    x = feats.reshape(len(feats), 3, 13)
    want = np.zeros_like(got)
    for j, sen in enumerate(senones):
        cb = model.senone_codebook[sen]
        for s in range(3):
            logn = -0.5 * (
                np.log(2 * np.pi * var[cb, s]).sum(-1) + ((x[:, s, None] - means[cb, s]) ** 2 / var[cb, s]).sum(-1)
            )
            want[:, j] += np.logaddexp.reduce(logn + model.log_mixw[s][:, sen], axis=1)
    np.testing.assert_allclose(got, want, atol=2e-2)
    # frames not asked for are not computed; the rest are the same whatever else is asked
    wanted = np.zeros(got.shape, dtype=bool)
    wanted[5:9, 3] = True
    part = model.senone_scores(feats, senones, frames=wanted, topn=128)
    np.testing.assert_allclose(part[5:9, 3], got[5:9, 3], atol=1e-3)
    assert np.isneginf(part[:5, 3]).all()
    # fewer Gaussians (the aligner uses two) give lower bounds, each no lower than with one fewer
    top1, top2 = model.senone_scores(feats, senones, topn=1), model.senone_scores(feats, senones, topn=2)
    assert (top1 <= top2 + 1e-6).all() and (top2 <= got + 1e-3).all()
