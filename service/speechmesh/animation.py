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
            self.offsets_ = self.template.offsets_from_weights(self.weights).astype(np.float32)
        return self.offsets_

    @property
    def vertices(self) -> np.ndarray:
        """T × V × 3 absolute vertices: template + offsets."""
        return self.template.vertices[None] + self.offsets

    @property
    def times(self) -> np.ndarray:
        """Time of each frame in seconds (frame i starts at i / fps)."""
        return np.arange(self.n_frames, dtype=np.float64) / self.fps
