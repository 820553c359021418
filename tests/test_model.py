"""The network of Fan et al. 2022: dimensions, batching exactness, ablations, styles, overfitting, ONNX."""

from __future__ import annotations

import inspect
import re
from dataclasses import MISSING, fields
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from torch.nn import functional as F

from speechmesh.errors import ModelDirError, UnknownStyleError
from speechmesh.model import (
    AudioOnly,
    ConcatFusion,
    JointAudioTextModel,
    ModelConfig,
    TensorFusion,
    TextOnly,
    contracted_outer_linear,
    count_parameters,
    sequence_mask,
    tensor_fusion,
)
from speechmesh.modeldir import ModelCard, load_model_dir, save_model_dir
from speechmesh.onnx_export import OnnxRunner, export_model, export_onnx
from speechmesh.onnx_parity import parity_check
from speechmesh.styles import style_vector
from speechmesh.training import TrainSettings


def lstm_params(inp: int, hidden: int) -> int:
    return 4 * (inp * hidden + hidden * hidden + 2 * hidden)  # PyTorch keeps two bias vectors


def linear(inp: int, out: int) -> int:
    return inp * out + out


def test_parameter_count_matches_the_papers_dimensions():
    # BIWI as in §4.2: GPT-2 small (768), six training subjects, 23370 vertices × 3 = 70110 outputs.
    cfg = ModelConfig(text_dim=768, n_styles=6, output_dim=70110)
    model = JointAudioTextModel(cfg)
    expected = (
        4 * (128 * 128 * 3 + 128)  # four dilated convolutions, 128 filters, kernel 3
        + linear(128 + 6, 128)  # style concat, FC 128
        + linear(768, 128) + linear(128, 64) + lstm_params(64, 64)  # text encoder
        + linear(129 * 65, 128)  # decoder FC over the 8385-d tensor fusion
        + 2 * lstm_params(128, 128) + 2 * lstm_params(256, 128)  # two bidirectional LSTMs of 128
        + linear(256, 70110)
    )  # fmt: skip
    assert count_parameters(model) == expected
    assert cfg.fused_dim == 8385
    assert [c.dilation[0] for c in model.audio_encoder.convs] == [1, 2, 4, 8]


def test_tensor_fusion_is_the_outer_product_with_a_constant_one():
    a = torch.tensor([[[2.0, 3.0]]])
    t = torch.tensor([[[5.0]]])
    fused = tensor_fusion(a, t)
    # [2, 3, 1] ⊗ [5, 1] flattened row-major
    assert fused.tolist() == [[[10.0, 2.0, 15.0, 3.0, 5.0, 1.0]]]


def random_batch(cfg: ModelConfig, lengths: list[int], seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    t = max(lengths)
    b = len(lengths)
    return (
        torch.randn(b, t, cfg.n_mels, generator=g) * 20 - 40,
        torch.randn(b, t, cfg.text_dim, generator=g),
        torch.eye(cfg.n_styles)[torch.arange(b) % cfg.n_styles],
        torch.tensor(lengths),
        torch.ones(b),
    )


@pytest.mark.parametrize("variant", [
    {}, {"modalities": "audio"}, {"modalities": "text"}, {"fusion": "concat"},
])  # fmt: skip
def test_output_shape_and_padded_batch_equals_each_sequence_alone(variant):
    cfg = ModelConfig(text_dim=48, n_styles=3, output_dim=12, **variant)
    model = JointAudioTextModel(cfg).eval()
    lengths = [90, 41, 7]
    mel, text, style, lens, present = random_batch(cfg, lengths)
    with torch.no_grad():
        out = model(mel, text, style, lens, present)
        assert out.shape == (3, 90, 12)
        for i, n in enumerate(lengths):
            alone = model(
                mel[i : i + 1, :n], text[i : i + 1, :n], style[i : i + 1], lens[i : i + 1], present[i : i + 1]
            )
            assert torch.allclose(alone[0], out[i, :n], atol=1e-5)
            assert torch.all(out[i, n:] == 0)


def test_blanking_text_removes_the_text_branch():
    cfg = ModelConfig(text_dim=16, n_styles=2, output_dim=4)
    model = JointAudioTextModel(cfg).eval()
    mel, text, style, lens, _ = random_batch(cfg, [30])
    with torch.no_grad():
        a = model(mel, text, style, lens, torch.zeros(1))
        b = model(mel, torch.randn_like(text), style, lens, torch.zeros(1))
        c = model(mel, text, style, lens, torch.ones(1))
    assert torch.allclose(a, b)  # audio-only output ignores whatever is in the text input
    assert not torch.allclose(a, c)


def test_style_changes_the_output_and_mixes_are_convex():
    styles = ["calm", "lively", "tense"]
    assert style_vector(styles, "lively").tolist() == [0, 1, 0]
    assert style_vector(styles, "LIVELY").tolist() == [0, 1, 0]
    assert np.allclose(style_vector(styles, None), [1 / 3] * 3)
    assert np.allclose(style_vector(styles, '{"calm": 0.25, "tense": 0.75}'), [0.25, 0, 0.75])
    with pytest.raises(UnknownStyleError, match="valid styles are: calm, lively, tense"):
        style_vector(styles, "grumpy")
    with pytest.raises(UnknownStyleError, match="sum to 1"):
        style_vector(styles, {"calm": 0.5})
    with pytest.raises(UnknownStyleError, match="negative"):
        style_vector(styles, {"calm": 1.5, "tense": -0.5})
    with pytest.raises(UnknownStyleError, match="not valid JSON"):
        style_vector(styles, "{calm")
    cfg = ModelConfig(text_dim=8, n_styles=3, output_dim=4)
    model = JointAudioTextModel(cfg).eval()
    mel, text, _, lens, present = random_batch(cfg, [20])
    with torch.no_grad():
        outs = [model(mel, text, torch.from_numpy(style_vector(styles, s))[None], lens, present) for s in styles]
    assert not torch.allclose(outs[0], outs[1])


def test_model_overfits_one_sequence():
    torch.manual_seed(0)
    cfg = ModelConfig(text_dim=32, n_styles=1, output_dim=8)
    model = JointAudioTextModel(cfg)
    t = 80
    mel, text, style, lens, present = random_batch(cfg, [t], seed=1)
    time = torch.linspace(0, 4 * np.pi, t)
    target = torch.stack([torch.sin(time * (k + 1) / 3) * 0.5 for k in range(8)], dim=-1)[None]
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(400):
        loss = ((model(mel, text, style, lens, present) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 100


def test_model_directory_round_trip_and_onnx_parity(tmp_path):
    cfg = ModelConfig(text_dim=24, n_styles=2, output_dim=10)
    model = JointAudioTextModel(cfg)
    model.set_mel_statistics(torch.full((128,), -40.0), torch.full((128,), 15.0))
    card = ModelCard(id="unit", config=cfg, styles=["a", "b"], basis_names=[f"s{i}" for i in range(10)])
    save_model_dir(tmp_path, model, card)
    loaded, loaded_card = load_model_dir(tmp_path)
    assert loaded_card.styles == ["a", "b"] and loaded_card.config == cfg
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])
    onnx_path = export_onnx(tmp_path)
    assert parity_check(tmp_path, onnx_path) <= 1e-4
    # dynamic axes: a batch size and length the export never saw
    mel, text, style, lens, present = random_batch(cfg, [233, 5, 64])
    with torch.no_grad():
        ref = loaded(mel, text, style, lens, present).numpy()
    got = OnnxRunner(onnx_path)(mel.numpy(), text.numpy(), style.numpy(), lens.numpy(), present.numpy())
    assert np.abs(ref - got).max() <= 1e-4


def test_onnx_providers_are_configurable_and_a_missing_one_says_what_to_install(tmp_path):
    cfg = ModelConfig(text_dim=24, n_styles=2, output_dim=10)
    card = ModelCard(id="unit", config=cfg, styles=["a", "b"], basis_names=[f"s{i}" for i in range(10)])
    save_model_dir(tmp_path, JointAudioTextModel(cfg), card)
    onnx_path = export_onnx(tmp_path)
    runner = OnnxRunner(onnx_path, providers=["CPUExecutionProvider"])
    assert runner.session.get_providers() == ["CPUExecutionProvider"]
    with pytest.raises(ModelDirError, match="CUDAExecutionProvider.*onnxruntime-gpu"):
        OnnxRunner(onnx_path, providers=["CUDAExecutionProvider", "CPUExecutionProvider"])


BUNDLED = Path(__file__).resolve().parents[1] / "service" / "speechmesh" / "models" / "default"


def fixed_batch(cfg: ModelConfig):
    """The fixed input of tests/data/default_model_forward.npz."""
    from speechmesh.inference import BatchInputs

    rng = np.random.default_rng(0)
    lengths = np.array([40, 25], np.int64)
    mel = (rng.standard_normal((2, 40, cfg.n_mels)) * 20 - 40).astype(np.float32)
    text = rng.standard_normal((2, 40, cfg.text_dim)).astype(np.float32)
    style = np.full((2, cfg.n_styles), 1.0 / cfg.n_styles, np.float32)
    style[1] = 0
    style[1, 2] = 1
    return BatchInputs(mel, text, style, lengths, np.array([1.0, 0.0], np.float32))


SAVED_FORWARD = Path(__file__).parent / "data" / "default_model_forward.npz"


def saved_forward(card) -> np.ndarray:
    """The saved output, after checking it was saved from this bundled model (a new bundled model saves its own)."""
    saved = np.load(SAVED_FORWARD)
    assert str(saved["model_id"]) == card.id, (
        f"{SAVED_FORWARD.name} holds {saved['model_id']}'s forward, the bundled model is {card.id}: save the new "
        "model's (its torch forward of fixed_batch) when the bundled model is replaced"
    )
    return saved["output"]


def test_the_bundled_model_loads_and_gives_the_outputs_it_gave_when_saved():
    """tests/data/default_model_forward.npz: the bundled model's output on this fixed input, saved when the model was
    bundled (first before the architecture config lost its training-only keys and the fusion became a module): any
    change to the model code, the weights' loading or the config that moves the outputs shows here."""
    model, card = load_model_dir(BUNDLED)
    assert card.training["text_dropout"] == 0.3  # the old card's config key, now where training settings live
    b = fixed_batch(model.cfg)
    with torch.no_grad():
        out = model(*(torch.from_numpy(a) for a in (b.mel, b.text, b.style, b.lengths, b.text_present))).numpy()
    np.testing.assert_allclose(out, saved_forward(card), atol=1e-5)


def test_the_shipped_graph_is_the_bundled_weights():
    """The package's model.onnx (what a torch-free server runs) gives the saved torch forward of the weights."""
    from speechmesh.inference import Predictor

    assert (BUNDLED / "model.onnx").is_file()
    predictor = Predictor(BUNDLED)
    out = predictor.run_batch(fixed_batch(predictor.card.config))
    np.testing.assert_allclose(out, saved_forward(predictor.card), atol=1e-5)


@pytest.mark.parametrize(("field", "value", "says"), [
    ("fusion", "Tensor", "fusion must be one of 'tensor', 'concat'"),  # trained the concat variant before
    ("modalities", "audio+video", "modalities must be one of"),
    ("n_mels", 0, "n_mels must be a positive integer"),
    ("output_dim", 3.5, "output_dim must be a positive integer"),
    ("decoder_lstm_layers", True, "decoder_lstm_layers must be a positive integer"),
    ("conv_kernel", 4, "conv_kernel must be odd"),
    ("conv_dilations", (1, 0), "conv_dilations must be positive integers"),
    ("phone_dim", -1, "phone_dim must be a non-negative integer"),
    ("phone_dim", 400, "cannot exceed text_dim"),
    ("leaky_slope", -0.2, "leaky_slope must be a number in"),
])  # fmt: skip
def test_config_rejects_bad_values_saying_which_and_why(field, value, says):
    with pytest.raises(ValueError, match=re.escape(says)):
        ModelConfig(**{field: value})
    with pytest.raises(ValueError, match=re.escape(says)):
        ModelConfig.from_dict({field: value})


def test_training_only_keys_live_in_the_training_settings_and_old_files_still_read():
    assert "text_dropout" not in {f.name for f in fields(ModelConfig)}
    assert ModelConfig.from_dict({"text_dropout": 0.3, "conv_dilations": [1, 2]}) == ModelConfig(conv_dilations=(1, 2))
    assert TrainSettings().text_dropout == 0.3
    old = TrainSettings(model={"text_dropout": 0.1, "fusion": "concat"})  # a settings file from before the split
    assert old.text_dropout == 0.1 and old.model == {"fusion": "concat"}
    for bad in (1.0, -0.1, "0.3"):
        with pytest.raises(ValueError, match="text_dropout must be a probability in"):
            TrainSettings(text_dropout=bad)
    with pytest.raises(ValueError, match="give lip_gap_weight above 0 too"):
        TrainSettings(contact_weight=2.0)  # it would pull on an opening nothing measures


@pytest.mark.parametrize(("variant", "fusion"), [
    ({}, TensorFusion), ({"fusion": "concat"}, ConcatFusion), ({"modalities": "audio"}, AudioOnly),
    ({"modalities": "text"}, TextOnly),
])  # fmt: skip
def test_the_fusion_is_chosen_once_and_adds_no_state(variant, fusion):
    cfg = ModelConfig(text_dim=8, n_styles=2, output_dim=4, **variant)
    model = JointAudioTextModel(cfg)
    assert type(model.fusion) is fusion
    assert not any(k.startswith("fusion.") for k in model.state_dict())
    assert "self.cfg" not in inspect.getsource(JointAudioTextModel.forward)  # no config tests per call


def test_every_config_field_has_a_default_and_a_comment():
    source = inspect.getsource(ModelConfig).splitlines()
    for f in fields(ModelConfig):
        assert f.default is not MISSING, f.name
        (line,) = [s for s in source if s.strip().startswith(f"{f.name}:")]
        assert "  # " in line, f"ModelConfig.{f.name} has no comment saying what it is"


def test_the_contracted_fusion_gives_the_outer_products_linear_layer_with_random_weights():
    g = torch.Generator().manual_seed(3)
    for b, t, i, j, o in [(1, 250, 129, 65, 128), (3, 17, 5, 7, 4)]:
        a, txt = torch.randn(b, t, i, generator=g), torch.randn(b, t, j, generator=g)
        weight, bias = torch.randn(o, i * j, generator=g) / (i * j) ** 0.5, torch.randn(o, generator=g)
        ref = F.linear(torch.einsum("bti,btj->btij", a, txt).flatten(-2), weight, bias)  # the formula, spelt out
        got = contracted_outer_linear(a, txt, weight.view(o, i, j), bias)
        assert got.shape == (b, t, o)
        torch.testing.assert_close(got, ref, atol=1e-5, rtol=0)
        weight[0, 1] += 1.0  # one weight of the flattened layout matters in the right place: (i=0, j=1)
        moved = contracted_outer_linear(a, txt, weight.view(o, i, j), bias) - got
        torch.testing.assert_close(moved[..., 0], a[..., 0] * txt[..., 1], atol=1e-5, rtol=0)


def test_the_contracted_fusion_gives_the_bundled_models_first_decoder_layer_on_its_own_features():
    model, _ = load_model_dir(BUNDLED)
    cfg = model.cfg
    mel, text, style, lens, present = random_batch(cfg, [250, 120])
    with torch.no_grad():
        mask = sequence_mask(lens, mel.shape[1])
        h_audio = model.audio_encoder((mel - model.mel_mean) / model.mel_std, style, mask)
        h_text = model.text_encoder(text, mask)
        fc_in = model.decoder.fc_in
        ref = F.linear(tensor_fusion(h_audio, h_text), fc_in.weight, fc_in.bias)  # B × T × 8385 → B × T × 128
        a, t = model.fusion(h_audio, h_text, style)
        got = contracted_outer_linear(a, t, fc_in.weight.view(128, 129, 65), fc_in.bias)
        assert torch.equal(fc_in((a, t)), ref)  # torch itself runs the outer product (faster there; see the class)
    assert ref.abs().max() > 1  # real activations, not a degenerate all-zero check
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=0)


def test_the_bundled_models_onnx_graph_contracts_the_fusion_uses_fused_lstms_and_matches_torch(tmp_path):
    path = export_onnx(BUNDLED, tmp_path / "model.onnx")
    graph = onnx.load(str(path)).graph
    shapes = {tuple(i.dims) for i in graph.initializer}
    assert (129, 128 * 65) in shapes  # the fc_in weight as the contraction's I × O·J constant
    assert not any(8385 in s for s in shapes)  # no weight over the 8385-wide outer product
    ops = [n.op_type for n in graph.node]
    assert ops.count("LSTM") == 5 and not {"Loop", "Scan"} & set(ops)  # ONNX Runtime's fused LSTM kernel
    assert parity_check(BUNDLED, path) <= 1e-5
    model, _ = load_model_dir(BUNDLED)
    old = export_model(model, tmp_path / "outer.onnx", contract_fusion=False)  # the graph before, for the benchmark
    assert any(8385 in tuple(i.dims) for i in onnx.load(str(old)).graph.initializer)
    assert model.decoder.fc_in.contract_in_export  # the export's choice did not stick to the model
    assert parity_check(BUNDLED, old) <= 1e-5


def test_ablations_keep_a_plain_first_decoder_layer_over_their_features():
    for variant, width in [
        ({"fusion": "concat"}, 128 + 64),
        ({"modalities": "audio"}, 128),
        ({"modalities": "text"}, 64 + 2),
    ]:
        model = JointAudioTextModel(ModelConfig(text_dim=8, n_styles=2, output_dim=4, **variant))
        assert type(model.decoder.fc_in) is torch.nn.Linear and model.decoder.fc_in.in_features == width
