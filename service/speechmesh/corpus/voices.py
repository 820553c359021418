"""The speech engines of the synthetic corpus: Debian's espeak-ng and festival, each run as a separate program.

``available_voices()`` lists what is installed: every English espeak-ng voice (en-us, en-gb, en-gb-scotland,
en-029, ...) with every installed variant (+m1..+m8, +f1..+f5, +klatt, named variants ...), and festival's voices
(kal_diphone, ked_diphone from festvox-kdlpc16k, cmu_us_slt_arctic_hts). espeak-ng's MBROLA voices are left out
(they need the separate mbrola program and voice data), as are variants that are not a human speaking voice
(whispers, robots, effects), because the corpus is meant to carry over to people.

``speak()`` synthesises one text to a 16 kHz mono 16-bit WAV. Rate is in words per minute (espeak-ng's scale,
175 = normal) and pitch on espeak-ng's 0..99 scale (50 = the voice's own); for festival the rate becomes a duration
stretch and the pitch a shift of ``(pitch - 50) * 0.12`` semitones (diphone voices: their intonation target mean;
the HTS voice: sox's pitch effect, since festival's HTS engine ignores pitch options).

Each voice is mapped to one teacher style by a stable hash of its name, so a voice keeps its style whatever else is
installed; the corpus's "subject" for an utterance is that style.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import soundfile as sf

from ..audio import SAMPLE_RATE, decode_audio
from ..errors import SpeechmeshError

ENGINES: tuple[str, ...] = ("espeak-ng", "festival")
DEFAULT_RATE = 175  # espeak-ng's normal speed, words per minute
DEFAULT_PITCH = 50  # espeak-ng's neutral pitch setting
SEMITONES_PER_PITCH_STEP = 0.12  # festival: pitch 25 -> -3 semitones, 75 -> +3 semitones
MIN_RATE, MAX_RATE = 80, 450
SPEAK_TIMEOUT_S = 60.0

# The Debian package that provides each program and festival voice; named in errors so the fix is one apt-get.
APT_PACKAGES: dict[str, str] = {
    "espeak-ng": "espeak-ng",
    "festival": "festival",
    "text2wave": "festival",
    "sox": "sox",
    "kal_diphone": "festvox-kallpc16k",
    "ked_diphone": "festvox-kdlpc16k",
    "cmu_us_slt_arctic_hts": "festvox-us-slt-hts",
}
# espeak-ng variants that are not a person's normal speaking voice.
_EXCLUDED_VARIANT = re.compile(r"whisper|robot|robosoft|demonic|announce|test|croak|\s", re.IGNORECASE)


class SynthesisError(SpeechmeshError):
    """A speech engine is missing, failed or produced no audio."""

    http_status = 500
    grpc_code = "FAILED_PRECONDITION"
    kind = "synthesis-failed"


@dataclass(frozen=True)
class Voice:
    """One installed synthetic voice and the teacher style it is mapped to.

    ``name`` is what the engine is given: an espeak-ng voice with its variant ("en-gb-scotland+f2") or a festival
    voice ("kal_diphone"). ``rate`` and ``pitch`` are the voice's defaults on espeak-ng's scales (None = the
    engine's own); ``speak`` may override them per utterance.
    """

    engine: str
    name: str
    style: str
    rate: int | None = None
    pitch: int | None = None
    gender: str = ""  # "M" / "F" as the engine reports it, "" when unknown
    accent: str = ""  # espeak-ng language code ("en-gb-scotland"); festival voices: "en-us" / "en-gb"

    @property
    def id(self) -> str:
        """A file-name-safe identifier, unique among voices."""
        return re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{self.engine}_{self.name}")


# --------------------------------------------------------------------------------------------- discovery


def _require(program: str) -> str:
    path = shutil.which(program)
    if path is None:
        package = APT_PACKAGES.get(program, program)
        raise SynthesisError(
            f"the program {program!r} is not installed; install the Debian package {package} "
            f"(sudo apt-get install {package})."
        )
    return path


def _run(cmd: list[str], *, text: str | None = None, timeout: float = SPEAK_TIMEOUT_S) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(
            cmd, input=text, capture_output=True, text=True, timeout=timeout, check=False, encoding="utf-8"
        )
    except subprocess.TimeoutExpired:
        raise SynthesisError(f"{Path(cmd[0]).name} did not finish within {timeout:g} s; try a shorter text.") from None
    except FileNotFoundError:
        _require(Path(cmd[0]).name)
        raise


def style_for_voice(name: str, styles: Sequence[str]) -> str:
    """The teacher style a voice is mapped to: a stable hash of its name over the sorted style names."""
    ordered = sorted(styles)
    if not ordered:
        raise ValueError("there are no teacher styles to map voices to")
    digest = hashlib.sha256(name.encode("utf-8")).digest()
    return ordered[int.from_bytes(digest[:8], "big") % len(ordered)]


def _teacher_styles() -> list[str]:
    from ..teacher.styles import TEACHER_STYLES

    return sorted(TEACHER_STYLES)


@lru_cache(maxsize=1)
def espeak_voices() -> tuple[tuple[str, str], ...]:
    """(language code, gender) of every installed English espeak-ng voice that needs no MBROLA; () if not installed."""
    if shutil.which("espeak-ng") is None:
        return ()
    out = _run(["espeak-ng", "--voices=en"], timeout=30).stdout
    found: dict[str, str] = {}
    for line in out.splitlines()[1:]:
        parts = line.split()
        # Columns: Pty Language Age/Gender VoiceName File [Other Languages]
        if len(parts) < 5 or not parts[1].startswith("en") or parts[4].startswith("mb/"):
            continue
        found.setdefault(parts[1], parts[2].rpartition("/")[2])
    return tuple(sorted(found.items()))


@lru_cache(maxsize=1)
def espeak_variants() -> tuple[tuple[str, str], ...]:
    """(variant file name, gender) of every installed espeak-ng variant that is a human speaking voice."""
    if shutil.which("espeak-ng") is None:
        return ()
    out = _run(["espeak-ng", "--voices=variant"], timeout=30).stdout
    found: dict[str, str] = {}
    for line in out.splitlines()[1:]:
        # Columns: Pty Language Age/Gender VoiceName File; the file ("!v/m3", "!v/Mr serious") ends the line.
        parts = line.split()
        if "!v/" not in line or len(parts) < 5:
            continue
        # "Other Languages" may follow the file after a run of spaces ("!v/Storm     (en-us 5)").
        name = re.split(r"\s{2,}", line[line.index("!v/") + 3 :].strip())[0]
        gender = parts[2].rpartition("/")[2]
        if not name or _EXCLUDED_VARIANT.search(name) or _EXCLUDED_VARIANT.search(parts[3]):
            continue
        found.setdefault(name, gender)
    return tuple(sorted(found.items()))


@lru_cache(maxsize=1)
def festival_voices() -> tuple[str, ...]:
    """Names of the installed festival voices, as festival itself lists them; () if festival is not installed."""
    if shutil.which("festival") is None or shutil.which("text2wave") is None:
        return ()
    out = _run(["festival", "--batch", "(print (voice.list))"], timeout=30).stdout
    match = re.search(r"\(([^()]*)\)", out)
    return tuple(sorted(match.group(1).split())) if match else ()


_FESTIVAL_INFO = {  # gender and accent of the festival voices the corpus knows
    "kal_diphone": ("M", "en-us"),
    "ked_diphone": ("M", "en-us"),
    "cmu_us_slt_arctic_hts": ("F", "en-us"),
}


def available_voices(styles: Sequence[str] | None = None) -> list[Voice]:
    """Every installed voice the corpus can use, sorted by engine then name, each mapped to one of ``styles``
    (default: the teacher rig's style names)."""
    names = list(styles) if styles is not None else _teacher_styles()
    voices: list[Voice] = []
    variants = espeak_variants()
    for lang, lang_gender in espeak_voices():
        voices.append(Voice("espeak-ng", lang, style_for_voice(lang, names), gender=lang_gender, accent=lang))
        for variant, gender in variants:
            name = f"{lang}+{variant}"
            voices.append(Voice("espeak-ng", name, style_for_voice(name, names), gender=gender, accent=lang))
    for name in festival_voices():
        gender, accent = _FESTIVAL_INFO.get(name, ("", "en"))
        voices.append(Voice("festival", name, style_for_voice(name, names), gender=gender, accent=accent))
    return voices


# --------------------------------------------------------------------------------------------- synthesis


def _check_prosody(rate: int | None, pitch: int | None) -> tuple[int, int]:
    rate = DEFAULT_RATE if rate is None else int(rate)
    pitch = DEFAULT_PITCH if pitch is None else int(pitch)
    if not MIN_RATE <= rate <= MAX_RATE:
        raise ValueError(f"rate must be {MIN_RATE}..{MAX_RATE} words per minute, got {rate}")
    if not 0 <= pitch <= 99:
        raise ValueError(f"pitch must be 0..99 (50 = the voice's own), got {pitch}")
    return rate, pitch


def _semitones(pitch: int) -> float:
    return (pitch - DEFAULT_PITCH) * SEMITONES_PER_PITCH_STEP


def _festival_setup(voice: str, rate: int, pitch: int) -> str:
    """The Scheme that selects a festival voice and sets its speed and pitch."""
    stretch = DEFAULT_RATE / rate
    factor = 2.0 ** (_semitones(pitch) / 12.0)
    parts = [f"(voice_{voice})"]
    if voice.endswith("_hts"):
        # festival's HTS engine has its own speed option and ignores Duration_Stretch.
        parts.append(f'(set! hts_engine_params (append hts_engine_params (list (list "-r" {1.0 / stretch:.4f}))))')
    else:
        parts.append(f"(Parameter.set 'Duration_Stretch (* {stretch:.4f} (Parameter.get 'Duration_Stretch)))")
        # Diphone voices take their pitch from the linear-regression intonation targets; an entry consed in
        # front shadows the voice's own (assoc finds the first).
        parts.append(
            "(if (assoc 'target_f0_mean int_lr_params) (set! int_lr_params (cons (list 'target_f0_mean "
            f"(* {factor:.5f} (car (cdr (assoc 'target_f0_mean int_lr_params))))) int_lr_params)))"
        )
    return "(begin " + " ".join(parts) + ")"


def _synthesise_raw(text: str, voice: Voice, raw: Path, rate: int, pitch: int, timeout: float) -> None:
    if voice.engine == "espeak-ng":
        _require("espeak-ng")
        cmd = ["espeak-ng", "-v", voice.name, "-s", str(rate), "-p", str(pitch), "-w", str(raw), "--stdin"]
        proc = _run(cmd, text=text, timeout=timeout)
    elif voice.engine == "festival":
        _require("text2wave")
        cmd = ["text2wave", "-o", str(raw), "-eval", _festival_setup(voice.name, rate, pitch)]
        proc = _run(cmd, text=text, timeout=timeout)
        # text2wave exits 0 even when the voice does not exist; its Scheme errors only show on stderr.
        if "SIOD ERROR" in proc.stderr or "unbound variable" in proc.stderr:
            package = APT_PACKAGES.get(voice.name, "the festvox package of that voice")
            raise SynthesisError(
                f"festival cannot use voice {voice.name!r} ({proc.stderr.strip()[-200:]}); install {package}."
            )
        if voice.name.endswith("_hts") and abs(_semitones(pitch)) > 1e-6 and raw.is_file():
            _require("sox")
            shifted = raw.with_name(raw.stem + "_p.wav")
            _run(
                ["sox", "-R", "-D", str(raw), str(shifted), "pitch", f"{_semitones(pitch) * 100:.1f}"], timeout=timeout
            )
            if shifted.is_file() and shifted.stat().st_size > 44:
                os.replace(shifted, raw)
    else:
        raise ValueError(f"unknown engine {voice.engine!r}; use one of {', '.join(ENGINES)}")
    if proc.returncode != 0 or not raw.is_file() or raw.stat().st_size <= 44:
        raise SynthesisError(
            f"{voice.engine} produced no audio for voice {voice.name!r} (exit {proc.returncode}: "
            f"{proc.stderr.strip()[-300:] or 'no message'})."
        )


def speak(
    text: str,
    voice: Voice,
    out_wav: Path,
    rate: int | None = None,
    pitch: int | None = None,
    *,
    timeout: float = SPEAK_TIMEOUT_S,
) -> Path:
    """Say ``text`` with ``voice`` into ``out_wav`` (16 kHz mono 16-bit PCM WAV, written atomically).

    ``rate``/``pitch`` default to the voice's own (then the engine's). Raises SynthesisError when the engine is not
    installed (naming its Debian package), fails, times out or says nothing.
    """
    if not isinstance(text, str) or not text.strip():
        raise ValueError("text to speak must be a non-empty string")
    rate, pitch = _check_prosody(rate if rate is not None else voice.rate, pitch if pitch is not None else voice.pitch)
    out_wav = Path(out_wav)
    out_wav.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="speechmesh-tts-") as tmp:
        raw = Path(tmp) / "raw.wav"
        # One line: engines treat newlines as sentence or paragraph breaks.
        _synthesise_raw(" ".join(text.split()), voice, raw, rate, pitch, timeout)
        audio = decode_audio(raw, max_seconds=float("inf"))
        samples = np.clip(audio.samples, -1.0, 1.0)
        part = Path(tmp) / "out.wav"
        sf.write(part, samples, SAMPLE_RATE, subtype="PCM_16", format="WAV")
        shutil.move(str(part), out_wav.with_name(out_wav.name + ".part"))
        os.replace(out_wav.with_name(out_wav.name + ".part"), out_wav)
    return out_wav
