"""A face template: neutral mesh, optional blendshape basis, region masks and named landmarks.

Everything downstream (metrics, exporters, retargeting) reads a template through this one type, so lip-sync
metrics, LVE and FDD work on any face that carries the metadata.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import TemplateError

# Regions every template should carry; metrics look them up by these names.
REGIONS = ("lips", "upper_face", "lower_face", "eyes")
LANDMARKS = (
    "upper_lip_mid", "lower_lip_mid", "mouth_corner_l", "mouth_corner_r",
    "brow_inner_l", "brow_inner_r", "upper_lid_l", "lower_lid_l", "upper_lid_r", "lower_lid_r",
)  # fmt: skip


@dataclass
class Template:
    """A neutral mesh with its metadata. ``basis`` is K × V × 3 (shape − neutral), named by ``basis_names``."""

    name: str
    vertices: np.ndarray  # V × 3 float32
    faces: np.ndarray  # F × 3 int32
    basis: np.ndarray | None = None  # K × V × 3 float32
    basis_names: list[str] = field(default_factory=list)
    regions: dict[str, np.ndarray] = field(default_factory=dict)  # name -> vertex indices
    landmarks: dict[str, int] = field(default_factory=dict)
    uvs: np.ndarray | None = None  # V × 2
    meters_per_unit: float = 1.0
    up_axis: str = "Y"

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    def region(self, name: str) -> np.ndarray:
        if name not in self.regions:
            raise TemplateError(
                f"template {self.name!r} has no {name!r} region (it has {sorted(self.regions)}); "
                "supply region masks with the template."
            )
        return self.regions[name]

    def offsets_from_weights(self, weights: np.ndarray) -> np.ndarray:
        """T × K weights to T × V × 3 vertex offsets through the basis."""
        if self.basis is None:
            raise TemplateError(f"template {self.name!r} has no blendshape basis to turn weights into offsets.")
        k = self.basis.shape[0]
        if weights.shape[-1] != k:
            raise TemplateError(f"weights have {weights.shape[-1]} channels but template {self.name!r} has {k} shapes.")
        return np.tensordot(weights.astype(np.float32), self.basis, axes=([weights.ndim - 1], [0]))

    def save(self, path: str | Path) -> None:
        """Write the template as one compressed npz (arrays plus JSON metadata)."""
        arrays: dict[str, np.ndarray] = {"vertices": self.vertices, "faces": self.faces}
        if self.basis is not None:
            arrays["basis"] = self.basis.astype(np.float16)
        if self.uvs is not None:
            arrays["uvs"] = self.uvs
        for region, idx in self.regions.items():
            arrays[f"region_{region}"] = np.asarray(idx, dtype=np.int32)
        meta = {
            "name": self.name,
            "basis_names": self.basis_names,
            "landmarks": self.landmarks,
            "meters_per_unit": self.meters_per_unit,
            "up_axis": self.up_axis,
        }
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        np.savez_compressed(path, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> Template:
        try:
            data = np.load(path)
            meta = json.loads(bytes(data["meta"]).decode())
        except (OSError, KeyError, ValueError) as exc:
            raise TemplateError(f"cannot read template file {path}: {exc}") from None
        return cls(
            name=meta["name"],
            vertices=data["vertices"].astype(np.float32),
            faces=data["faces"].astype(np.int32),
            basis=data["basis"].astype(np.float32) if "basis" in data else None,
            basis_names=list(meta.get("basis_names", [])),
            regions={k[len("region_") :]: data[k] for k in data.files if k.startswith("region_")},
            landmarks={k: int(v) for k, v in meta.get("landmarks", {}).items()},
            uvs=data["uvs"] if "uvs" in data.files else None,
            meters_per_unit=float(meta.get("meters_per_unit", 1.0)),
            up_axis=str(meta.get("up_axis", "Y")),
        )
