"""Basis fitting: per-frame vertex offsets back to bounded blendshape weights."""

from __future__ import annotations

import numpy as np
import pytest

from speechmesh.errors import TemplateError
from speechmesh.face.basis_fit import BasisFitter, fit_weights
from speechmesh.face.default import default_template
from speechmesh.face.template import Template


@pytest.fixture(scope="module")
def head() -> Template:
    return default_template()


def test_recovers_known_weights_on_the_default_head(head: Template) -> None:
    rng = np.random.default_rng(0)
    w = rng.uniform(0.0, 1.0, (250, 52)).astype(np.float32)
    w[rng.uniform(size=w.shape) < 0.6] = 0.0  # speech frames are sparse and often sit on the bounds
    offsets = head.offsets_from_weights(w)
    result = fit_weights(offsets, head)
    assert result.weights.shape == (250, 52)
    assert np.abs(result.weights - w).max() < 1e-3
    assert result.rms < 1e-6 and result.residual_rms.shape == (250,)


def test_weights_stay_in_bounds_and_the_residual_reports_the_rest(head: Template) -> None:
    k = head.basis_names.index("jawOpen")
    over = 2.0 * head.basis[k]  # twice the full jaw opening: not reachable with weights in [0, 1]
    r = fit_weights(over, head)
    assert r.weights.min() >= 0.0 and r.weights.max() <= 1.0
    assert r.weights[0, k] == pytest.approx(1.0, abs=1e-4)
    assert r.residual_rms[0] > 0.2 * r.offsets_rms[0]
    rng = np.random.default_rng(1)
    noise = rng.normal(0.0, 1e-4, head.vertices.shape).astype(np.float32)
    w = np.zeros((1, 52), np.float32)
    w[0, k] = 0.5
    noisy = fit_weights(head.offsets_from_weights(w)[0] + noise, head)
    assert noisy.weights[0, k] == pytest.approx(0.5, abs=0.01)
    assert noisy.residual_rms[0] == pytest.approx(np.sqrt(3) * 1e-4, rel=0.1)  # per-vertex RMS of 3-D noise


def test_fitter_over_a_vertex_subset(head: Template) -> None:
    lips = head.region("lips")
    w = np.zeros((3, 52), np.float32)
    w[:, head.basis_names.index("mouthFunnel")] = [0.2, 0.5, 0.9]
    fitter = BasisFitter(head, vertices=lips)
    r = fitter.fit(head.offsets_from_weights(w))  # full-mesh offsets are cut down to the subset
    assert r.weights[:, head.basis_names.index("mouthFunnel")] == pytest.approx([0.2, 0.5, 0.9], abs=1e-3)


def test_bad_inputs(head: Template) -> None:
    with pytest.raises(TemplateError, match=r"T × 11958 × 3|offsets must be"):
        fit_weights(np.zeros((2, 10, 3), np.float32), head)
    bare = Template("bare", head.vertices, head.faces)
    with pytest.raises(TemplateError, match="no blendshape basis"):
        fit_weights(np.zeros((1, head.n_vertices, 3), np.float32), bare)
