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
