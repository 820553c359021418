"""The auxiliary lip-opening loss: the direction is the default head's real opening, the loss is zero when equal."""

from __future__ import annotations

import numpy as np
import torch

from speechmesh.face.arkit import ARKIT_BLENDSHAPES
from speechmesh.face.default import default_template
from speechmesh.lipsync_metrics import lip_gap, lip_gap_direction
from speechmesh.training import lip_gap_loss


def test_lip_gap_direction_reproduces_the_measured_gap():
    template = default_template()
    rng = np.random.default_rng(0)
    weights = rng.uniform(0, 1, (20, 52)) * (rng.uniform(size=(20, 52)) < 0.2)
    direction = lip_gap_direction(template, ARKIT_BLENDSHAPES)
    assert np.allclose(np.maximum(weights @ direction, 0), lip_gap(weights, template))
    jaw = ARKIT_BLENDSHAPES.index("jawOpen")
    close = ARKIT_BLENDSHAPES.index("mouthClose")
    assert direction[jaw] > 0.01  # jawOpen = 1 parts the lips by more than a centimetre
    assert direction[close] < 0  # mouthClose brings them back


def test_lip_gap_loss_is_zero_only_when_openings_agree():
    direction = torch.tensor([1.0, -1.0, 0.0])
    target = torch.tensor([[[0.5, 0.0, 0.3], [0.2, 0.2, 0.0]]])
    lengths = torch.tensor([2])
    assert lip_gap_loss(target, target, lengths, direction) == 0
    same_gap_other_shapes = target.clone()
    same_gap_other_shapes[..., 2] = 0.9  # a channel that does not move the lips
    assert lip_gap_loss(same_gap_other_shapes, target, lengths, direction) == 0
    opened = target.clone()
    opened[0, 1, 0] = 0.6  # the closed frame now opens by 0.4
    assert torch.isclose(lip_gap_loss(opened, target, lengths, direction), torch.tensor(0.4**2 / 2))


def test_frames_without_ground_truth_count_in_no_loss():
    from speechmesh.training import masked_mse

    target = torch.tensor([[[0.5, 0.1], [float("nan"), float("nan")], [0.2, 0.2], [0.0, 0.0]]])
    pred = torch.tensor([[[0.5, 0.1], [9.0, 9.0], [0.2, 0.4], [7.0, 7.0]]])
    lengths = torch.tensor([3])  # the last frame is padding
    assert torch.isclose(masked_mse(pred, target, lengths), torch.tensor(0.2**2 / 4))  # 2 frames × 2 channels
    assert torch.isfinite(lip_gap_loss(pred, target, lengths, torch.tensor([1.0, 0.0])))
    loss = masked_mse(pred.requires_grad_(), target, lengths)
    loss.backward()
    assert torch.isfinite(pred.grad).all() and (pred.grad[0, 1] == 0).all()


def test_warm_start_begins_as_the_old_model(tmp_path):
    """A warm start with phone columns added and a new style gives the old outputs where the inputs agree."""
    from speechmesh.model import JointAudioTextModel, ModelConfig
    from speechmesh.modeldir import read_card
    from speechmesh.text_features import PHONES
    from speechmesh.training import warm_start
    from test_server_support import STYLES, make_model_dir

    old_dir = make_model_dir(tmp_path / "old")
    old_cfg = read_card(old_dir).config
    from safetensors.torch import load_file

    old = JointAudioTextModel(old_cfg)
    old.load_state_dict(load_file(str(old_dir / "model.safetensors")))
    styles = ["aaa_new", *STYLES]  # the new style sorts first: columns are matched by name, not position
    cfg = ModelConfig(**{**old_cfg.to_dict(), "conv_dilations": tuple(old_cfg.conv_dilations),
                         "text_dim": old_cfg.text_dim + len(PHONES), "phone_dim": len(PHONES),
                         "n_styles": len(styles)})  # fmt: skip
    new = JointAudioTextModel(cfg)
    report = warm_start(new, styles, old_dir)
    assert "widened (text_encoder.fc1.weight)" in report
    torch.manual_seed(0)
    t = 30
    mel, text = torch.randn(1, t, 128) * 10 - 40, torch.randn(1, t, old_cfg.text_dim)
    phones = torch.rand(1, t, len(PHONES))
    lengths, present = torch.tensor([t]), torch.tensor([1.0])
    old.eval()
    new.eval()
    with torch.no_grad():
        for k, name in enumerate(STYLES):
            style_old = torch.nn.functional.one_hot(torch.tensor([k]), len(STYLES)).float()
            style_new = torch.nn.functional.one_hot(torch.tensor([styles.index(name)]), len(styles)).float()
            expected = old(mel, text, style_old, lengths, present)
            got = new(mel, torch.cat([text, phones], -1), style_new, lengths, present)
            assert torch.allclose(expected, got, atol=1e-5)  # new phone columns start at zero
        mean_style = torch.full((1, len(STYLES)), 1.0 / len(STYLES))
        new_style = torch.nn.functional.one_hot(torch.tensor([0]), len(styles)).float()
        assert torch.allclose(old(mel, text, mean_style, lengths, present),
                              new(mel, torch.cat([text, phones], -1), new_style, lengths, present), atol=1e-5)  # fmt: skip


def test_closure_weights_weigh_the_frames_of_bilabials():
    from types import SimpleNamespace

    from speechmesh.training import bilabial_shares, closure_weights
    from speechmesh.words import Phone

    phones = [Phone("AH", 0.0, 0.08), Phone("B", 0.08, 0.16), Phone("M", 0.20, 0.22)]
    item = SimpleNamespace(target=np.zeros((8, 52)), features=SimpleNamespace(phones=phones))
    w = closure_weights([bilabial_shares(item, 25.0)], 10.0)
    assert w.shape == (1, 8)
    assert torch.allclose(w[0], torch.tensor([1.0, 1.0, 11.0, 11.0, 1.0, 6.0, 1.0, 1.0]))
    direction = torch.tensor([1.0] + [0.0] * 51)
    target = torch.zeros(1, 8, 52)
    pred = torch.zeros(1, 8, 52)
    pred[0, 2, 0] = 0.1  # open where the lips must meet
    lengths = torch.tensor([8])
    assert torch.isclose(
        lip_gap_loss(pred, target, lengths, direction, w), 11 * lip_gap_loss(pred, target, lengths, direction)
    )


def test_contact_frames_are_bilabial_frames_where_the_target_lips_are_shut():
    from types import SimpleNamespace

    from speechmesh.training import contact_frames
    from speechmesh.words import Phone

    direction = torch.tensor([1.0] + [0.0] * 51)  # the opening is channel 0
    target = np.zeros((8, 52))
    target[:, 0] = [0.5, 0.4, 0.0, 0.3, 0.5, 0.05, 0.5, float("nan")]  # median opening 0.4: shut at ≤ 0.08
    target[7] = np.nan  # a lost face
    phones = [Phone("AH", 0.0, 0.08), Phone("B", 0.08, 0.16), Phone("M", 0.20, 0.24), Phone("P", 0.28, 0.32)]
    item = SimpleNamespace(target=target, features=SimpleNamespace(phones=phones))
    contact = contact_frames(item, 25.0, direction)
    # frame 2: B, shut; frame 3: B but open in the target (the speaker did not shut there); frame 5: M, nearly
    # shut (0.05 ≤ 0.08); frame 7: P, but its face was lost
    assert contact.tolist() == [0, 0, 1, 0, 0, 1, 0, 0]


def test_contact_loss_pulls_at_open_contact_frames_only_and_linearly():
    from speechmesh.training import contact_loss, padded_rows

    direction = torch.tensor([1.0, 0.0])
    target = torch.zeros(1, 4, 2)
    lengths = torch.tensor([4])
    contact = padded_rows([np.array([0, 1, 1, 0], np.float32)])
    pred = torch.zeros(1, 4, 2)
    assert contact_loss(pred, target, lengths, direction, contact) == 0
    pred[0, 0, 0] = 0.5  # open, but not at a contact frame
    pred[0, 1, 0] = -0.3  # "more than shut" counts as shut (the opening is floored)
    assert contact_loss(pred, target, lengths, direction, contact) == 0
    pred[0, 2, 0] = 0.02
    small = contact_loss(pred, target, lengths, direction, contact)
    pred[0, 2, 0] = 0.04
    twice = contact_loss(pred, target, lengths, direction, contact)
    assert torch.isclose(small, torch.tensor(0.02 / 4)) and torch.isclose(twice, 2 * small)  # L1: no fading near 0
    pred.requires_grad_()
    contact_loss(pred, target, lengths, direction, contact).backward()
    assert pred.grad[0, 2, 0] > 0 and pred.grad[0, 0].abs().sum() == 0
