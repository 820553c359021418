"""The contract tests' one table of cases: each runs through every transport (test_contract.py).

Good inputs must give the same numbers on every transport; bad inputs the same error: the same problem kind and
detail, REST's HTTP status and gRPC's status code as listed here (the mapping of errors.py / problems.py).
Clips are real speech from ../shared/speech, the shortest ones, so the whole table stays fast.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
SPEECH = REPO.parent / "shared" / "speech"

# ten of clubs (1.1 s), go forward ten meters (2.8 s), he was not an ill disposed young man (3.0 s)
CARDS = "cmusphinx_cards_001.wav"
GOFORWARD = "cmusphinx_goforward.wav"
LIBRIVOX = "librivox_sense_sensibility_0880.wav"
CARDS_WORDS = [{"word": "ten", "start": 0.05, "end": 0.34}, {"word": "of", "start": 0.34, "end": 0.46},
               {"word": "clubs", "start": 0.46, "end": 0.95}]  # fmt: skip
NOT_AUDIO = b"this is a text file, not audio\n" * 64


@dataclass(frozen=True)
class Problem:
    """The error a bad input must get on every transport."""

    kind: str  # REST problem kind; gRPC trailing metadata `speechmesh-kind`
    status: int  # REST HTTP status
    code: str  # gRPC status code name
    says: str  # a part of the detail that tells the caller what is wrong
    # the detail names the transport's own field (REST's multipart `audio`, gRPC's AnimateRequest.audio), so it is
    # the same within each transport family but not across them
    per_transport_detail: bool = False


@dataclass(frozen=True)
class Case:
    id: str
    audio: str | bytes  # a clip of ../shared/speech by name, or the bytes themselves
    text: str | None = None
    words: list[dict[str, Any]] | None = None
    style: str | dict[str, float] | None = None
    # a backend name; an unknown one is a number, so that REST's text and gRPC's open enum carry the same value
    backend: str | None = None
    format: str | None = None  # None: each transport's arrays (REST npz, gRPC raw arrays); else sent as it is
    content: str = "weights"
    expect: Problem | None = None  # None: a good input
    word_source: str | None = None  # good input: where its words must come from (REST's X-Word-Source names)
    transcribe: bool | None = False  # None: not sent, so each front end's default (recognise the speech) applies

    @property
    def good(self) -> bool:
        return self.expect is None

    def audio_bytes(self) -> bytes:
        return SPEECH.joinpath(self.audio).read_bytes() if isinstance(self.audio, str) else self.audio

    def audio_path(self) -> Path | None:
        return SPEECH / self.audio if isinstance(self.audio, str) else None

    @property
    def backend_number(self) -> int:
        """The proto's Backend enum value (an unknown backend is the number it is written as)."""
        known = {None: 0, "model": 1, "procedural": 2}
        return known[self.backend] if self.backend in known else int(self.backend)  # type: ignore[arg-type]

    @property
    def content_enum(self) -> str:
        return f"CONTENT_{self.content.upper()}"


CASES: list[Case] = [
    # --- good inputs ---
    Case("transcript", GOFORWARD, text="go forward ten meters", word_source="alignment"),
    Case("word_timestamps", CARDS, words=CARDS_WORDS, style="calm", word_source="caller"),
    Case("audio_only", LIBRIVOX, word_source="none"),
    Case("recognised", GOFORWARD, transcribe=None, word_source="transcription"),  # REST and gRPC default alike
    Case("procedural", CARDS, text="ten of clubs", backend="procedural", word_source="alignment"),
    Case("style_mix", CARDS, words=CARDS_WORDS, style={"calm": 0.25, "stern": 0.75}, word_source="caller"),
    Case("offsets", CARDS, words=CARDS_WORDS, content="offsets", word_source="caller"),
    # --- bad inputs ---
    Case("no_audio", b"", text="ten of clubs",
         expect=Problem("missing-audio", 400, "INVALID_ARGUMENT", "no audio", per_transport_detail=True)),
    Case("unreadable_audio", NOT_AUDIO, text="ten of clubs",
         expect=Problem("unreadable-audio", 415, "INVALID_ARGUMENT", "not readable audio")),
    Case("words_start_after_end", CARDS, words=[{"word": "ten", "start": 0.5, "end": 0.4}],
         expect=Problem("invalid-words", 400, "INVALID_ARGUMENT", "every word must end after it starts")),
    Case("words_decreasing", CARDS, words=[{"word": "ten", "start": 0.5, "end": 0.7},
                                           {"word": "of", "start": 0.2, "end": 0.4}],
         expect=Problem("invalid-words", 400, "INVALID_ARGUMENT", "words[1]")),
    Case("unknown_style", CARDS, text="ten of clubs", style="grumpy",
         expect=Problem("unknown-style", 400, "INVALID_ARGUMENT", "unknown style 'grumpy'")),
    Case("unknown_format", CARDS, text="ten of clubs", format="xyz",
         expect=Problem("unknown-format", 400, "INVALID_ARGUMENT", "'xyz'")),
    Case("unknown_backend", CARDS, text="ten of clubs", backend="7",
         expect=Problem("unknown-backend", 400, "INVALID_ARGUMENT", "unknown backend '7'")),
]  # fmt: skip
GOOD = [c for c in CASES if c.good]
BAD = [c for c in CASES if not c.good]
BY_ID = {c.id: c for c in CASES}
