"""The text model as an ONNX graph: built from the folder without torch, equal to transformers' BertModel, cached by
content, and the serving path for the bundled MiniLM free of torch and transformers."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from speechmesh import text_features, text_onnx
from speechmesh.errors import ModelDirError
from speechmesh.text_features import resolve_text_model, word_embeddings

ROOT = Path(__file__).resolve().parents[1]

SENTENCES = [
    "I can't believe you did that to me",
    "It's 3.14 o'clock and 1,000,000 people paid $5.99 (or 50%) on the 3rd of May, 2024!",
    "She said: \"don't won't y'all\" -- then left... e-mail me at U.S.A. self-driving.",
    "naïve café Zürich résumé ÀÉÎ and 日本語 with emoji 🙂 ok",
    "ALL CAPS WORDS and MiXeD CaSe tokens like iPhone McDonald's",
    "[CLS] [SEP] [MASK] literal special tokens \u200b zero width",
]

# Runs in a fresh interpreter in which torch and transformers cannot be imported at all, as on a serving image
# without the train extra: any import of them, however indirect, fails the computation.
BLOCK_TORCH = """
import importlib.abc, sys
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "transformers"):
            raise ImportError(f"{name} is blocked in this test")
        return None
sys.meta_path.insert(0, _Block())
"""


def _long_words() -> list[str]:
    """About 700 tokens of varied text: more than MiniLM's 512 positions, so it runs as overlapping windows."""
    base = " ".join(SENTENCES[:3]).split(" ")
    return [base[(i * 7) % len(base)] for i in range(380)]


def _run_fresh(code: str, tmp_path: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "SPEECHMESH_CACHE": str(tmp_path / "cache"),
           "PYTHONPATH": os.pathsep.join([str(ROOT / "service"), os.environ.get("PYTHONPATH", "")])}  # fmt: skip
    return subprocess.run([sys.executable, "-c", BLOCK_TORCH + textwrap.dedent(code)], env=env, capture_output=True,
                          text=True, timeout=300)  # fmt: skip


@pytest.fixture(scope="module")
def minilm_torch() -> text_features._TextModel:
    """The bundled MiniLM through transformers and torch: the reference the ONNX graph must reproduce."""
    return text_features._load_torch(resolve_text_model(None))


def test_bundled_minilm_runs_on_onnx_runtime() -> None:
    model = text_features._get_model(None)
    assert model.engine == "onnx"
    assert isinstance(model.forward, text_onnx.BertOnnxEncoder)
    assert model.forward.path == text_onnx.text_onnx_path(resolve_text_model(None))
    assert (model.dim, model.max_tokens) == (384, 512)


@pytest.mark.parametrize("words", [s.split(" ") for s in SENTENCES] + [_long_words()], ids=[*range(6), "long"])
def test_onnx_word_vectors_equal_torch_ones(words: list[str], minilm_torch: text_features._TextModel) -> None:
    onnx_model = text_features._get_model(None)
    # Same tokens and token-to-word map from tokenizers alone as from transformers' tokenizer (no truncation to the
    # 128 tokens tokenizer.json carries, no padding, the same [CLS]/[SEP]).
    assert onnx_model.tokenize(words) == minilm_torch.tokenize(words)
    got = word_embeddings(words)
    expected = text_features._word_vectors(minilm_torch, words)
    assert got.shape == expected.shape == (len(words), 384)
    assert np.abs(got - expected).max() <= 1e-4


def test_long_input_is_windowed_not_truncated() -> None:
    words = _long_words()
    ids, _ = text_features._get_model(None).tokenize(words)
    assert len(ids) > 512  # so the windows, not the tokenizer, bound the length
    vectors = word_embeddings(words)
    assert np.isfinite(vectors).all() and (np.linalg.norm(vectors, axis=1) > 1).all()


def test_serving_path_imports_neither_torch_nor_transformers(tmp_path: Path) -> None:
    # A fresh cache too, so the graph is also built here from the weights without torch.
    done = _run_fresh(
        """
        import sys
        from speechmesh.text_features import text_frame_features, word_embeddings
        from speechmesh.words import Word
        v = word_embeddings("the quick brown fox can't jump over 3 lazy dogs".split())
        f = text_frame_features([Word("hello", 0.1, 0.5), Word("there", 0.6, 0.9)], 40, 25.0)
        assert v.shape == (10, 384) and f.shape == (40, 384) and f.any()
        print("loaded:", sorted(m for m in ("torch", "transformers") if m in sys.modules))
        """,
        tmp_path,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "loaded: []"
    assert list((tmp_path / "cache" / "onnx").glob("text-*.onnx"))


def test_other_model_types_without_torch_name_the_train_extra(tmp_path: Path) -> None:
    folder = tmp_path / "gpt2"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"model_type": "gpt2"}))
    done = _run_fresh(
        f"""
        from speechmesh.errors import ModelDirError
        from speechmesh.text_features import word_embeddings
        try:
            word_embeddings(["hello"], model={str(folder)!r})
        except ModelDirError as exc:
            print(exc.detail)
        """,
        tmp_path,
    )
    assert done.returncode == 0, done.stderr
    assert "pip install speechmesh[train]" in done.stdout and "'gpt2'" in done.stdout


# --- the builder on other BERT folders ---------------------------------------------------------------------------


def _save_tiny_bert(folder: Path, act: str, task_head: bool, lower_case: bool) -> Path:
    """A random 2-layer BERT with MiniLM's tokenizer files, saved as save_pretrained writes it."""
    import torch
    from transformers import BertConfig, BertForMaskedLM, BertModel

    torch.manual_seed(0)
    config = BertConfig(vocab_size=30522, hidden_size=32, num_hidden_layers=2, num_attention_heads=4,
                        intermediate_size=48, max_position_embeddings=40, hidden_act=act, layer_norm_eps=1e-7)  # fmt: skip
    model = (BertForMaskedLM if task_head else BertModel)(config).eval()
    folder.mkdir(parents=True)
    model.save_pretrained(folder)
    minilm = Path(resolve_text_model(None))
    for name in ("tokenizer.json", "vocab.txt", "special_tokens_map.json"):
        shutil.copy(minilm / name, folder / name)
    tokenizer_config = json.loads((minilm / "tokenizer_config.json").read_text())
    tokenizer_config.update(do_lower_case=lower_case, model_max_length=40)
    (folder / "tokenizer_config.json").write_text(json.dumps(tokenizer_config))
    return folder


@pytest.mark.parametrize(
    ("act", "task_head", "lower_case"),
    [("gelu_new", False, True), ("relu", True, False), ("silu", False, False)],
    ids=["gelu_new", "relu-masked-lm-cased", "silu-cased"],
)
def test_builder_matches_transformers_on_other_bert_folders(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, act: str, task_head: bool, lower_case: bool
) -> None:
    monkeypatch.setenv("SPEECHMESH_CACHE", str(tmp_path / "cache"))
    folder = _save_tiny_bert(tmp_path / "bert", act, task_head, lower_case)
    assert text_onnx.onnx_builds(folder)
    onnx_model = text_features._load_onnx(str(folder))
    torch_model = text_features._load_torch(str(folder))
    assert (onnx_model.engine, onnx_model.max_tokens) == ("onnx", 40)
    # 40 positions: this sentence needs several windows.
    words = "The Quick brown FOX can't jump over 3 lazy dogs, said McDonald's Zürich office in May".split(" ") * 3
    assert onnx_model.tokenize(words) == torch_model.tokenize(words)
    got = text_features._word_vectors(onnx_model, words)
    expected = text_features._word_vectors(torch_model, words)
    assert np.abs(got - expected).max() <= 1e-4
    if not lower_case:  # the stated do_lower_case=False reached the tokenizer: "The" and "the" differ
        assert onnx_model.tokenize(["The"])[0] != onnx_model.tokenize(["the"])[0]


def test_graph_is_cached_by_content_and_written_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SPEECHMESH_CACHE", str(tmp_path / "cache"))
    folder = _save_tiny_bert(tmp_path / "bert", "gelu", False, True)
    path = text_onnx.ensure_text_onnx(folder)
    assert path.parent == tmp_path / "cache" / "onnx" and path.is_file()
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left behind
    stamp = path.stat().st_mtime_ns
    assert text_onnx.ensure_text_onnx(folder) == path and path.stat().st_mtime_ns == stamp  # found, not rebuilt

    original = (folder / "config.json").read_text()
    config = json.loads(original)
    (folder / "config.json").write_text(json.dumps({**config, "layer_norm_eps": 1e-5}))
    assert text_onnx.text_onnx_path(folder) != path  # changed config: a new graph, never the stale one
    (folder / "config.json").write_text(original)
    assert text_onnx.text_onnx_path(folder) == path

    weights = folder / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one byte in the middle, the file's size and times kept
    stat = weights.stat()
    weights.write_bytes(bytes(data))
    os.utime(weights, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert text_onnx.text_onnx_path(folder) == path  # the key reads the head, the tail, the size and the time
    weights.write_bytes(bytes(data))  # rewritten now: a new modification time
    assert text_onnx.text_onnx_path(folder) != path  # retrained or replaced weights never reuse the stale graph


def test_cli_builds_the_graph(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setenv("SPEECHMESH_CACHE", str(tmp_path / "cache"))
    folder = _save_tiny_bert(tmp_path / "bert", "gelu", False, True)
    assert text_onnx.main([str(folder)]) == 0
    assert Path(capsys.readouterr().out.split(" (")[0]) == text_onnx.text_onnx_path(folder)
    (folder / "config.json").write_text(json.dumps({"model_type": "roberta"}))
    assert text_onnx.main([str(folder)]) == 2
    assert "model_type is 'roberta', not 'bert'" in capsys.readouterr().err


def test_bad_bert_folders_are_clear_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SPEECHMESH_CACHE", str(tmp_path / "cache"))
    folder = _save_tiny_bert(tmp_path / "bert", "gelu", False, True)
    config = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**config, "num_attention_heads": 5}))
    with pytest.raises(ModelDirError, match="does not divide by num_attention_heads 5"):
        text_onnx.build_bert_graph(folder)
    (folder / "config.json").write_text(json.dumps({**config, "hidden_size": 64}))
    with pytest.raises(ModelDirError, match=r"has shape \(30522, 32\), but config.json implies \(30522, 64\)"):
        text_onnx.build_bert_graph(folder)
    (folder / "config.json").write_text(json.dumps(config))
    (folder / "model.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(ModelDirError, match="cannot read"):
        text_onnx.build_bert_graph(folder)


def test_thread_count_must_be_positive() -> None:
    with pytest.raises(ValueError, match="positive integer"):
        text_features.set_text_model_threads(0)


def test_a_prebuilt_graph_is_used_before_the_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An image builds the graph into SPEECHMESH_PREBUILT, so a fresh (empty) cache volume neither hides it nor
    makes every replica build its own."""
    folder = _save_tiny_bert(tmp_path / "bert", "gelu", False, True)
    monkeypatch.setenv("SPEECHMESH_CACHE", str(tmp_path / "image"))
    built = text_onnx.ensure_text_onnx(folder)
    monkeypatch.setenv("SPEECHMESH_PREBUILT", str(tmp_path / "image"))
    monkeypatch.setenv("SPEECHMESH_CACHE", str(tmp_path / "volume"))
    assert text_onnx.ensure_text_onnx(folder) == built
    assert not (tmp_path / "volume").exists()  # nothing built or written into the cache
    monkeypatch.setenv("SPEECHMESH_PREBUILT", str(tmp_path / "elsewhere"))  # without it there: built in the cache
    assert text_onnx.ensure_text_onnx(folder).parent == tmp_path / "volume" / "onnx"
