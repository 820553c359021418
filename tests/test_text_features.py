"""Text branch input: contextual word vectors from local models, frame layout and the 16-frame smoothing."""

from __future__ import annotations

import json
import shutil
import socket
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch

from speechmesh.errors import ModelDirError
from speechmesh.text_features import (
    DEFAULT_TEXT_MODEL,
    frames_from_words,
    resolve_text_model,
    smooth_frames,
    text_frame_features,
    text_model_info,
    word_embeddings,
)
from speechmesh.words import Word

TRAINING_TEXT = [
    "the cat sat on the mat",
    "a quick brown fox jumps over the lazy dog",
    "she sells sea shells by the sea shore",
    "the dog and the cat sat by the sea",
]


def _save_tiny_gpt2(folder: Path, n_positions: int = 64) -> Path:
    """A randomly initialised 2-layer GPT-2 and a byte-level BPE trained here, saved like a hub checkpoint."""
    from tokenizers import ByteLevelBPETokenizer
    from transformers import GPT2Config, GPT2Model, GPT2TokenizerFast

    bpe = ByteLevelBPETokenizer()
    bpe.train_from_iterator(TRAINING_TEXT, vocab_size=300, min_frequency=1, special_tokens=["<|endoftext|>"])
    eot = "<|endoftext|>"
    tokenizer = GPT2TokenizerFast(tokenizer_object=bpe._tokenizer, bos_token=eot, eos_token=eot, unk_token=eot)
    torch.manual_seed(0)
    config = GPT2Config(
        n_layer=2,
        n_head=2,
        n_embd=32,
        n_positions=n_positions,
        vocab_size=len(tokenizer),
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
    )
    folder.mkdir(parents=True, exist_ok=True)
    tokenizer.save_pretrained(folder)
    GPT2Model(config).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def tiny_gpt2(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _save_tiny_gpt2(tmp_path_factory.mktemp("tiny-gpt2"))


@pytest.fixture(scope="module")
def short_gpt2(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Same kind of model, but only 16 positions, so ordinary sentences need several windows."""
    return _save_tiny_gpt2(tmp_path_factory.mktemp("short-gpt2"), n_positions=16)


def _words(text: str) -> list[str]:
    return text.split(" ")


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


# --- MiniLM (default) -------------------------------------------------------------------------------------------


def test_default_model_is_the_bundled_384d_minilm() -> None:
    info = text_model_info()
    assert info.name == DEFAULT_TEXT_MODEL == "minilm"
    assert info.dim == 384
    assert Path(info.path).is_dir() and (Path(info.path) / "config.json").is_file()
    assert resolve_text_model(None) == resolve_text_model("MiniLM") == resolve_text_model("") == info.path


def test_minilm_vectors_one_per_word_deterministic() -> None:
    words = _words("I can't believe you did that to me")
    first = word_embeddings(words)
    second = word_embeddings(list(words))
    assert first.shape == (8, 384) and first.dtype == np.float32
    assert np.isfinite(first).all() and (np.linalg.norm(first, axis=1) > 1).all()
    np.testing.assert_array_equal(first, second)


def test_minilm_vectors_are_contextual() -> None:
    river = word_embeddings(_words("we sat on the river bank"))
    money = word_embeddings(_words("she deposited cash at the bank"))
    alone = word_embeddings(["bank"])
    # Same word, different sentences: clearly different vectors (cosine ~0.78 for this pair).
    assert _cos(river[-1], money[-1]) < 0.9
    assert _cos(river[-1], alone[0]) < 0.95
    # The shared word "the" also changes with its sentence.
    assert not np.allclose(river[3], money[4], atol=1e-3)


def test_minilm_windows_inputs_longer_than_512_positions() -> None:
    from transformers import AutoTokenizer

    vocab = ["the", "cat", "sat", "on", "a", "mat", "and", "looked", "at", "dog"]
    words = [vocab[(i * 7 + i // 10) % len(vocab)] for i in range(600)]
    tok = AutoTokenizer.from_pretrained(resolve_text_model(None), local_files_only=True)
    assert len(tok(words, is_split_into_words=True, add_special_tokens=False)["input_ids"]) == 600

    vectors = word_embeddings(words)
    assert vectors.shape == (600, 384) and np.isfinite(vectors).all()
    # 600 one-token words with 510 positions for text: windows [0, 510) and [90, 600). Words near either end are
    # taken from the window that reaches that end, so they equal a plain run on that window's words.
    head = word_embeddings(words[:510])
    tail = word_embeddings(words[-510:])
    np.testing.assert_allclose(vectors[:80], head[:80], atol=1e-5)
    np.testing.assert_allclose(vectors[-80:], tail[-80:], atol=1e-5)
    assert not np.allclose(vectors[300], head[300], atol=1e-3)  # middle words do come from the second window


def test_word_without_tokens_gets_zeros_and_empty_list_gives_empty_array() -> None:
    vectors = word_embeddings(["\u200b", "hello"])
    assert vectors.shape == (2, 384)
    assert not vectors[0].any() and np.linalg.norm(vectors[1]) > 1
    assert word_embeddings([]).shape == (0, 384)


def test_concurrent_calls_match_sequential_ones() -> None:
    sentences = [_words(f"sentence number {n} is spoken here {'very ' * n}slowly") for n in range(6)]
    expected = [word_embeddings(s) for s in sentences]
    with ThreadPoolExecutor(max_workers=3) as pool:
        got = list(pool.map(word_embeddings, sentences * 2))
    for e, g in zip(expected * 2, got, strict=True):
        np.testing.assert_allclose(g, e, atol=1e-5)


# --- GPT-2 style models from a folder ---------------------------------------------------------------------------


def test_tiny_gpt2_folder_gives_32d_mean_pooled_subwords(tiny_gpt2: Path) -> None:
    from transformers import AutoTokenizer, GPT2Model

    words = ["the", "zebrafish", "sat", "on", "the", "mat"]
    vectors = word_embeddings(words, model=str(tiny_gpt2))
    assert vectors.shape == (6, 32) and vectors.dtype == np.float32
    info = text_model_info(tiny_gpt2)  # a Path works as well as a str
    assert (info.dim, info.path, info.name) == (32, str(tiny_gpt2.resolve()), str(tiny_gpt2.resolve()))

    # Manual reference: each word tokenized with its leading space ("Ġ"), the model run on the concatenation,
    # then the rows of each word averaged.
    tok = AutoTokenizer.from_pretrained(tiny_gpt2, add_prefix_space=True)
    pieces = [tok(" " + w, add_special_tokens=False)["input_ids"] for w in words]
    assert len(pieces[1]) > 3, "zebrafish should split into several subwords"
    assert tok.convert_ids_to_tokens(pieces[0]) == ["Ġthe"]
    model = GPT2Model.from_pretrained(tiny_gpt2).eval()
    with torch.no_grad():
        hidden = model(torch.tensor([sum(pieces, [])])).last_hidden_state[0].numpy()
    bounds = np.cumsum([0] + [len(p) for p in pieces])
    manual = np.stack([hidden[a:b].mean(axis=0) for a, b in zip(bounds[:-1], bounds[1:], strict=True)])
    np.testing.assert_allclose(vectors, manual, atol=1e-5)
    assert not np.allclose(vectors[1], hidden[bounds[1]], atol=1e-4)  # pooled, not just the first subword


def test_causal_model_beyond_its_positions_is_windowed(short_gpt2: Path) -> None:
    words = _words("the quick brown fox jumps over the lazy dog and the cat sat on the mat by the sea shore")
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(short_gpt2, add_prefix_space=True)
    # Windows of 16 tokens start every 8 tokens, so more than 24 tokens means three or more windows.
    assert len(tok(words, is_split_into_words=True)["input_ids"]) > 16 + 8
    vectors = word_embeddings(words, model=str(short_gpt2))
    assert vectors.shape == (len(words), 32) and np.isfinite(vectors).all()
    # The opening words come from the first window; a causal model sees only the left context there,
    # so they match a run on those words alone.
    np.testing.assert_allclose(vectors[:3], word_embeddings(words[:3], model=str(short_gpt2)), atol=1e-5)


def test_loading_never_touches_the_network(tiny_gpt2: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    fresh = shutil.copytree(tiny_gpt2, tmp_path / "copy")  # a folder the cache has not seen
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    monkeypatch.setenv("TRANSFORMERS_OFFLINE", "0")
    attempts: list[object] = []

    def refuse(*args: object, **kwargs: object) -> None:
        attempts.append(args)
        raise OSError("network disabled in this test")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    vectors = word_embeddings(["the", "cat"], model=str(fresh))
    assert vectors.shape == (2, 32)
    assert attempts == []


def test_concurrent_first_loads_share_one_model(tiny_gpt2: Path, tmp_path: Path) -> None:
    from speechmesh import text_features

    fresh = str(shutil.copytree(tiny_gpt2, tmp_path / "copy"))
    barrier = threading.Barrier(3)

    def load(_: int) -> object:
        barrier.wait()
        return text_features._get_model(fresh)

    with ThreadPoolExecutor(max_workers=3) as pool:
        models = list(pool.map(load, range(3)))
    assert models[0] is models[1] is models[2]


# --- errors -----------------------------------------------------------------------------------------------------


def test_unknown_model_name_or_folder_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ModelDirError, match="neither 'minilm' nor an existing folder"):
        word_embeddings(["hello"], model="gpt2-definitely-not-a-folder")
    with pytest.raises(ModelDirError, match="never downloaded"):
        resolve_text_model(str(tmp_path / "missing"))
    with pytest.raises(ModelDirError, match="no config.json"):
        resolve_text_model(str(tmp_path))


def test_broken_model_folder_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "gpt2"}))
    with pytest.raises(ModelDirError, match="cannot load the text model") as err:
        text_model_info(str(tmp_path))
    assert str(tmp_path) in err.value.detail


# --- frames -----------------------------------------------------------------------------------------------------

A, B, C, D = np.eye(4, dtype=np.float32) * np.array([1, 2, 3, 4], dtype=np.float32)[:, None]


def test_words_repeat_over_their_frames_with_zero_pauses_at_25fps() -> None:
    words = [
        Word("a", 0.00, 0.10),  # frames round(0)..round(2.5)-1 = 0..2 (half up)
        Word("b", 0.20, 0.28),  # 5..6; frames 3-4 are a pause
        Word("c", 0.31, 0.33),  # 7.75..8.25 rounds to an empty range: gets frame floor(0.32*25) = 8
        Word("d", 0.40, 0.48),  # 10..11; frames 9, 12, 13 stay zero
    ]
    got = frames_from_words(words, np.stack([A, B, C, D]), n_frames=14, fps=25)
    z = np.zeros(4, dtype=np.float32)
    expected = np.stack([A, A, A, z, z, B, B, z, C, z, D, D, z, z])
    np.testing.assert_array_equal(got, expected)
    assert got.dtype == np.float32


def test_short_words_are_never_lost_and_the_end_is_cut() -> None:
    words = [
        Word("long", 0.00, 0.20),  # frames 0..4
        Word("blip", 0.125, 0.135),  # inside frame 3: overrides "long" there
        Word("x", 0.16, 0.17),  # x and y both fall into frame 4: averaged
        Word("y", 0.17, 0.175),
        Word("tail", 0.30, 0.50),  # frames 8..12, cut to 8..9 by n_frames=10
        Word("late", 0.45, 0.6),  # starts after the last frame: dropped
    ]
    got = frames_from_words(words, np.stack([A, B, C, D, A + B, D]), n_frames=10, fps=25)
    z = np.zeros(4, dtype=np.float32)
    expected = np.stack([A, A, A, B, (C + D) / 2, z, z, z, A + B, A + B])
    np.testing.assert_array_equal(got, expected)


def test_sub_frame_word_at_the_last_frame_is_kept() -> None:
    got = frames_from_words([Word("end", 3.99, 4.01)], A[None], n_frames=100, fps=25)
    assert np.flatnonzero(got.any(axis=1)).tolist() == [99]


@pytest.mark.parametrize(
    ("fps", "first", "last"),
    [(25, 10, 19), (30, 12, 23), (60, 24, 47)],  # a word over [0.4, 0.8) s: frames round(0.4 fps)..round(0.8 fps)-1
)
def test_frame_layout_and_smoothing_at_common_frame_rates(fps: int, first: int, last: int) -> None:
    n = 2 * fps
    frames = frames_from_words([Word("hi", 0.4, 0.8)], np.ones((1, 1), np.float32), n_frames=n, fps=fps)
    assert np.flatnonzero(frames[:, 0]).tolist() == list(range(first, last + 1))
    smooth = smooth_frames(frames)[:, 0]
    # Frame i averages frames i-8 .. i+7: the count of word frames in that window, over 16.
    expected = np.array([len(set(range(i - 8, i + 8)) & set(range(first, last + 1))) / 16 for i in range(n)])
    np.testing.assert_allclose(smooth, expected, atol=1e-7)
    assert smooth[first - 7] == pytest.approx(1 / 16)  # the word's first frame is this window's newest (i+7)
    assert smooth[first - 8] == 0.0
    assert smooth[last + 8] == pytest.approx(1 / 16)  # ...and its last frame this window's oldest (i-8)
    assert smooth[last + 9] == 0.0
    assert smooth.max() == pytest.approx(min(last - first + 1, 16) / 16)


def test_smoothing_an_impulse_spreads_it_over_16_frames() -> None:
    x = np.zeros((30, 2), dtype=np.float32)
    x[10] = [16.0, -32.0]
    got = smooth_frames(x)
    assert got.shape == (30, 2) and got.dtype == np.float32
    expected = np.zeros((30, 2), dtype=np.float32)
    expected[3:19] = [1.0, -2.0]  # frames 10-7 .. 10+8 have the impulse within their window
    np.testing.assert_array_equal(got, expected)


def test_smoothing_a_constant_fades_at_the_edges_because_of_zero_padding() -> None:
    got = smooth_frames(np.full((20, 1), 16.0))[:, 0]
    # Frame i sees frames max(0, i-8) .. min(19, i+7); each contributes 16/16 = 1.
    expected = [8, 9, 10, 11, 12, 13, 14, 15, 16, 16, 16, 16, 16, 15, 14, 13, 12, 11, 10, 9]
    np.testing.assert_array_equal(got, expected)
    shorter = smooth_frames(np.full((5, 1), 16.0))[:, 0]  # shorter than the window
    np.testing.assert_array_equal(shorter, [5, 5, 5, 5, 5])
    assert smooth_frames(np.zeros((0, 3))).shape == (0, 3)


def test_text_frame_features_end_to_end_with_minilm() -> None:
    words = [Word("hello", 0.10, 0.50), Word("there", 0.55, 0.90), Word("friend", 2.00, 2.40)]
    fps, n = 30, 120
    got = text_frame_features(words, n, fps)
    assert got.shape == (n, 384) and got.dtype == np.float32
    active = np.flatnonzero(np.abs(got).sum(axis=1) > 0)
    # Word frames: 3..14, 17..26 and 60..71; a frame is non-zero when its window (8 back, 7 ahead) meets one.
    assert active.tolist() == list(range(0, 35)) + list(range(53, 80))
    vectors = word_embeddings([w.word for w in words])
    np.testing.assert_allclose(got[60 + 7], vectors[2] * 12 / 16, atol=1e-5)  # window 59..74 holds all 12
    empty = text_frame_features([], 10, 25.0)
    assert empty.shape == (10, 384) and not empty.any()
