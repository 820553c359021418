"""Imported once by the forkserver that preprocessing processes fork from: it warms what every worker needs.

The bundled text model, a first mel (numpy's FFT), the aligner's acoustic model and pronouncing dictionary, the VADER lexicon (emotion=auto reads the
words with it) and the default head are loaded here, before any worker exists, so each forked worker starts warm in a
fraction of a second and shares those pages copy-on-write instead of loading its own copy. BLAS (and torch, when it is loaded) is held to one thread first: a
process that forks must not have started a thread pool. Nothing here may raise (it would stop the forkserver); a failure
only means the workers warm themselves up instead.
"""

from __future__ import annotations

import logging


def _warm() -> None:
    import numpy as np

    from .pool import limit_compute_threads

    limit_compute_threads(1)
    from ..alignment import align
    from ..audio import Audio, mel_features
    from ..face.default import default_template
    from ..teacher.upper_face import word_valences
    from ..text_features import word_embeddings
    from ..words import Word

    audio = Audio((0.05 * np.random.default_rng(0).standard_normal(16000)).astype(np.float32))
    mel_features(audio, 25.0)
    align(audio, "hello")
    word_embeddings(["hello", "world"])
    word_valences([Word("hello", 0.0, 0.5)])
    default_template()


try:
    _warm()
except Exception:  # noqa: BLE001 - see the module docstring
    logging.getLogger("speechmesh.server").warning("forkserver warm-up failed; workers warm up on their own",
                                                   exc_info=True)  # fmt: skip
