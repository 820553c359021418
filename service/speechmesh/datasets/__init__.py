"""Datasets for training and evaluation: FaceFormer-layout BIWI/VOCASET folders, JSON-lines manifests, and the
Live Link Face importer. Everything comes back as one ``Dataset`` type; ``load_target`` reads a target at any fps.
"""

from .base import Dataset, Example, OutputSpace, load_dataset, load_datasets, load_target, resample_frames
from .livelink import import_livelink
from .manifest import write_manifest

__all__ = [
    "Dataset",
    "Example",
    "OutputSpace",
    "import_livelink",
    "load_dataset",
    "load_datasets",
    "load_target",
    "resample_frames",
    "write_manifest",
]
