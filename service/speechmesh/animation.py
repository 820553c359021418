"""The result of the pipeline: what every exporter turns into bytes."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .face.template import Template
from .words import Word


@dataclass
class Animation:
    """Per-frame face motion on a template, at ``fps``, for exactly ``duration`` seconds of audio.

    ``weights`` (T × K, named by ``weight_names``) is present when the model or a basis fit gives them;
    ``offsets`` (T × V × 3) is always derivable: from the model directly, or as weights × basis.
    """

    fps: float
    duration: float
    template: Template
    weights: np.ndarray | None = None
    weight_names: list[str] = field(default_factory=list)
    offsets_: np.ndarray | None = None
    words: list[Word] = field(default_factory=list)
    model_id: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        if self.weights is not None:
            return int(self.weights.shape[0])
        assert self.offsets_ is not None
        return int(self.offsets_.shape[0])

    @property
    def offsets(self) -> np.ndarray:
        """T × V × 3 vertex offsets from the template."""
        if self.offsets_ is None:
            assert self.weights is not None
            self.offsets_ = self.template.offsets_from_weights(self.weights_in_basis_order()).astype(np.float32)
        return self.offsets_

    def weights_in_basis_order(self) -> np.ndarray:
        """The weights laid out as the template's basis (by name), zero for shapes the animation lacks."""
        assert self.weights is not None
        basis_names = list(self.template.basis_names)
        if self.weight_names == basis_names or not self.weight_names:
            return self.weights
        index = {n: i for i, n in enumerate(self.weight_names)}
        out = np.zeros((self.weights.shape[0], len(basis_names)), np.float32)
        for j, name in enumerate(basis_names):
            if name in index:
                out[:, j] = self.weights[:, index[name]]
        return out

    @property
    def vertices(self) -> np.ndarray:
        """T × V × 3 absolute vertices: template + offsets."""
        return self.template.vertices[None] + self.offsets

    @property
    def times(self) -> np.ndarray:
        """Time of each frame in seconds (frame i starts at i / fps)."""
        return np.arange(self.n_frames, dtype=np.float64) / self.fps
