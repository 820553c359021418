"""atheris: audio.decode_audio on arbitrary bytes. A typed SpeechmeshError is a correct answer; anything else
(an uncaught exception, a crash in libsndfile) is a bug.

    python fuzz/fuzz_audio.py CORPUS_DIR -atheris_runs=2000 -max_total_time=30
"""

import sys

import atheris

with atheris.instrument_imports(include=["speechmesh"]):
    from speechmesh.audio import decode_audio
    from speechmesh.errors import SpeechmeshError


def test_one_input(data: bytes) -> None:
    try:
        audio = decode_audio(data, max_seconds=2.0)  # a low limit keeps a header that claims hours cheap
    except SpeechmeshError:
        return
    assert audio.samples.ndim == 1 and audio.sample_rate == 16000 and 0.1 <= audio.duration <= 2.0 + 1e-3


if __name__ == "__main__":
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()
