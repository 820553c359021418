"""Training corpora: synthetic speech from espeak-ng and festival, and real speech, labelled by the teacher rig.

The names below are loaded on first use (PEP 562): ``speechmesh``'s argument parser imports ``corpus.cli`` for
every command, and importing this package must not load what synthesis and labelling use (scipy.signal alone
takes seconds in a cold process).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# eager: a function of the same name as its module, which a lazy import would shadow with the module
from .augment import augment

if TYPE_CHECKING:
    from .real import RealSummary, pseudo_label_real
    from .sentences import Sentence, generate_sentences
    from .synth import SynthSummary, synth_corpus
    from .voices import SynthesisError, Voice, available_voices, speak

_HOME = {"RealSummary": "real", "pseudo_label_real": "real", "Sentence": "sentences",
         "generate_sentences": "sentences", "SynthSummary": "synth", "synth_corpus": "synth",
         "SynthesisError": "voices", "Voice": "voices", "available_voices": "voices", "speak": "voices"}  # fmt: skip

__all__ = [
    "RealSummary",
    "Sentence",
    "SynthSummary",
    "SynthesisError",
    "Voice",
    "augment",
    "available_voices",
    "generate_sentences",
    "pseudo_label_real",
    "speak",
    "synth_corpus",
]


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
