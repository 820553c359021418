"""atheris: words.parse_words and styles.style_vector (the model's and the teacher's style parsing) on arbitrary
text. The first byte picks the parser; a typed SpeechmeshError is a correct answer, anything else a bug.

    python fuzz/fuzz_words.py CORPUS_DIR -atheris_runs=20000 -max_total_time=30
"""

import math
import sys

import atheris

with atheris.instrument_imports(include=["speechmesh"]):
    from speechmesh.errors import SpeechmeshError
    from speechmesh.pipeline import Pipeline
    from speechmesh.styles import style_vector
    from speechmesh.words import parse_words

STYLES = ["calm", "lively", "Neutral"]


def test_one_input(data: bytes) -> None:
    if not data:
        return
    which, body = data[0] % 3, data[1:]
    fdp = atheris.FuzzedDataProvider(body)
    try:
        if which == 0:
            raw = body if len(body) % 2 else body.decode("utf-8", "replace")  # bytes and text both
            words = parse_words(raw, duration=None if len(body) % 3 == 0 else 5.0)
            assert words and all(0 <= w.start < w.end and math.isfinite(w.end) for w in words)
        elif which == 1:
            vec = style_vector(STYLES, fdp.ConsumeUnicodeNoSurrogates(len(body)))
            assert vec.shape == (3,) and abs(float(vec.sum()) - 1) < 1e-3 and (vec >= 0).all()
        else:
            Pipeline._teacher_style(fdp.ConsumeUnicodeNoSurrogates(len(body)))
    except SpeechmeshError:
        return


if __name__ == "__main__":
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()
