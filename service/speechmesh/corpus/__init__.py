"""Training corpora: synthetic speech from espeak-ng and festival, and real speech, labelled by the teacher rig."""

from .augment import augment
from .real import RealSummary, pseudo_label_real
from .sentences import Sentence, generate_sentences
from .synth import SynthSummary, synth_corpus
from .voices import SynthesisError, Voice, available_voices, speak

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
