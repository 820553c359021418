"""English phone → viseme table: per-phone targets for the lower face, with Cohen–Massaro dominance parameters.

Targets are given on a small set of symmetric *articulation channels* (``LIP_CHANNELS`` plus ``jaw``) that
``lower_face`` blends over time and ``rig`` maps to ARKit names. Each channel of each phone has its own
dominance, as in Cohen & Massaro (1993): a consonant that does not care about rounding (S, T, K...) has a
low dominance on the rounding channels, so it takes the rounding of its vowel neighbours, while its jaw
dominance can be high (sibilants need the teeth close). Values are for the neutral style; styles scale them.

Lip closure for bilabials is not left to blending (a blend of an open vowel and a closed P is half open):
``closes_lips`` marks them, and the rig closes the lips over whatever jaw opening the blend gives.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..words import BILABIALS as BILABIALS  # defined once in words.py; importable from here as before

# Symmetric channels the viseme table speaks in; ``rig.LIP_CHANNEL_TO_ARKIT`` names their ARKit shapes.
LIP_CHANNELS: tuple[str, ...] = (
    "funnel", "pucker", "stretch", "smile", "rollLower", "rollUpper", "shrugLower", "shrugUpper",
    "lowerDown", "upperUp", "tongueOut", "jawForward",
)  # fmt: skip
CHANNELS: tuple[str, ...] = ("jaw", *LIP_CHANNELS)

# Channel groups share a default dominance per phone (overridable per channel).
_ROUND = ("funnel", "pucker")
_SPREAD = ("stretch", "smile")
_OPEN = ("lowerDown", "upperUp")
_TUCK = ("rollLower", "rollUpper", "shrugLower", "shrugUpper", "tongueOut", "jawForward")

VOWELS: frozenset[str] = frozenset("AA AE AH AO AW AY EH ER EY IH IY OW OY UH UW".split())
LABIODENTALS: frozenset[str] = frozenset({"F", "V"})
ROUNDED: frozenset[str] = frozenset({"UW", "OW", "W", "UH", "AO", "OY", "SH", "ZH", "CH", "JH", "R", "ER"})
# Phones during which the vocal folds normally vibrate (pitch is measured only there).
VOICED: frozenset[str] = VOWELS | frozenset("B D G JH L M N NG R V W Y Z ZH DH".split())
SILENCE: frozenset[str] = frozenset({"SIL", "SP", "SPN", "NSN", "<SIL>", "", "PAU", "H#", "#"})


@dataclass(frozen=True)
class Viseme:
    """Targets of one phone (or one half of a diphthong) and how strongly and how far it imposes them.

    ``targets``: channel → value in [0, 1] (``jaw`` is jawOpen before style and loudness scaling); channels
    left out have target 0. ``dominance``: channel-group default α (keys ``jaw``, ``round``, ``spread``,
    ``open``, ``tuck``), with ``channel_dominance`` overriding single channels. ``rate`` (1/s) is θ of the
    dominance function exp(-θ·τ): larger means the phone's influence falls off faster outside its span.
    ``anticipation`` < 1 stretches the influence *before* the phone (anticipatory coarticulation, strongest
    for lip rounding).
    """

    targets: dict[str, float]
    dominance: dict[str, float]
    rate: float = 28.0
    anticipation: float = 0.8
    channel_dominance: dict[str, float] = field(default_factory=dict)

    def alpha(self, channel: str) -> float:
        if channel in self.channel_dominance:
            return self.channel_dominance[channel]
        if channel == "jaw":
            return self.dominance["jaw"]
        for group, names in (("round", _ROUND), ("spread", _SPREAD), ("open", _OPEN), ("tuck", _TUCK)):
            if channel in names:
                return self.dominance[group]
        raise KeyError(channel)


def _vowel(jaw: float, rate: float = 22.0, anticipation: float = 0.8, **targets: float) -> Viseme:
    # Vowels own the jaw and lip opening; their rounding/spreading is strong but shareable.
    return Viseme(
        {"jaw": jaw, **targets},
        {"jaw": 0.6, "round": 0.5, "spread": 0.4, "open": 0.5, "tuck": 0.3},
        rate=rate,
        anticipation=anticipation,
    )


def _cons(jaw: float, jaw_dom: float, lip_dom: float = 0.06, rate: float = 30.0, **targets: float) -> Viseme:
    # Lingual consonants: the lips are free (low dominance), so they take their neighbours' shapes.
    return Viseme(
        {"jaw": jaw, **targets},
        {"jaw": jaw_dom, "round": lip_dom, "spread": lip_dom, "open": lip_dom, "tuck": 0.2},
        rate=rate,
    )


_ROUND_VOWEL_DOM = {"jaw": 0.6, "round": 0.9, "spread": 0.6, "open": 0.5, "tuck": 0.3}

VISEMES: dict[str, Viseme] = {
    # open and mid vowels: jaw opening follows openness
    "AA": _vowel(0.55, lowerDown=0.30, upperUp=0.10),
    "AE": _vowel(0.50, lowerDown=0.30, upperUp=0.15, stretch=0.20),
    "AH": _vowel(0.40, lowerDown=0.20, upperUp=0.08),
    "EH": _vowel(0.38, lowerDown=0.20, upperUp=0.10, stretch=0.18),
    "ER": Viseme({"jaw": 0.24, "funnel": 0.30, "pucker": 0.20, "upperUp": 0.08}, _ROUND_VOWEL_DOM, rate=22.0),
    "IH": _vowel(0.22, lowerDown=0.10, stretch=0.25, smile=0.08),
    "IY": _vowel(0.15, lowerDown=0.08, stretch=0.38, smile=0.15),
    # rounded vowels: pucker and funnel, with long anticipation
    "AO": Viseme({"jaw": 0.48, "funnel": 0.40, "pucker": 0.10, "lowerDown": 0.15}, _ROUND_VOWEL_DOM, 22.0, 0.6),
    "UH": Viseme({"jaw": 0.22, "funnel": 0.30, "pucker": 0.35}, _ROUND_VOWEL_DOM, 22.0, 0.6),
    "UW": Viseme({"jaw": 0.16, "funnel": 0.30, "pucker": 0.70}, _ROUND_VOWEL_DOM, 20.0, 0.5),
    # Diphthongs are split into two halves by lower_face; these are the halves.
    "AW": _vowel(0.52, lowerDown=0.25, upperUp=0.10),
    "AY": _vowel(0.50, lowerDown=0.25, upperUp=0.10),
    "EY": _vowel(0.32, lowerDown=0.15, stretch=0.25),
    "OW": Viseme({"jaw": 0.36, "funnel": 0.55, "pucker": 0.30}, _ROUND_VOWEL_DOM, 22.0, 0.6),
    "OY": Viseme({"jaw": 0.40, "funnel": 0.45, "pucker": 0.15}, _ROUND_VOWEL_DOM, 22.0, 0.6),
    # bilabials: jaw nearly closed, lips closed by the rig (``closes_lips``), a little rolled in
    "P": Viseme(
        {"jaw": 0.07, "rollUpper": 0.10, "rollLower": 0.12},
        {"jaw": 0.5, "round": 0.05, "spread": 0.3, "open": 1.0, "tuck": 0.6},
        rate=34.0,
    ),  # fmt: skip
    "B": Viseme(
        {"jaw": 0.08, "rollUpper": 0.08, "rollLower": 0.10},
        {"jaw": 0.5, "round": 0.05, "spread": 0.3, "open": 1.0, "tuck": 0.6},
        rate=34.0,
    ),  # fmt: skip
    "M": Viseme(
        {"jaw": 0.08, "rollUpper": 0.06, "rollLower": 0.08},
        {"jaw": 0.45, "round": 0.05, "spread": 0.3, "open": 1.0, "tuck": 0.6},
        rate=34.0,
    ),  # fmt: skip
    # labiodentals: lower lip tucked under the upper teeth
    "F": Viseme(
        {"jaw": 0.10, "rollLower": 0.65, "shrugLower": 0.20, "upperUp": 0.18, "lowerDown": 0.0},
        {"jaw": 0.55, "round": 0.08, "spread": 0.2, "open": 0.8, "tuck": 1.0},
        rate=32.0,
    ),  # fmt: skip
    "V": Viseme(
        {"jaw": 0.10, "rollLower": 0.55, "shrugLower": 0.18, "upperUp": 0.15, "lowerDown": 0.0},
        {"jaw": 0.55, "round": 0.08, "spread": 0.2, "open": 0.8, "tuck": 1.0},
        rate=32.0,
    ),  # fmt: skip
    # dentals: tongue tip between the teeth
    "TH": _cons(0.13, 0.45, tongueOut=0.30, upperUp=0.08),
    "DH": _cons(0.12, 0.35, tongueOut=0.22, upperUp=0.06),
    # alveolars and sibilants: teeth close (high jaw dominance), lips free or spread
    "S": _cons(0.06, 0.75, lip_dom=0.12, stretch=0.18, lowerDown=0.08, upperUp=0.06),
    "Z": _cons(0.06, 0.70, lip_dom=0.12, stretch=0.16, lowerDown=0.08, upperUp=0.06),
    "T": _cons(0.12, 0.35),
    "D": _cons(0.13, 0.30),
    "N": _cons(0.12, 0.30),
    "L": _cons(0.18, 0.25),
    # post-alveolars: lips flared forward
    "SH": Viseme(
        {"jaw": 0.08, "funnel": 0.45, "pucker": 0.15, "upperUp": 0.15, "lowerDown": 0.12},
        {"jaw": 0.7, "round": 0.7, "spread": 0.5, "open": 0.4, "tuck": 0.2},
        rate=30.0,
    ),  # fmt: skip
    "ZH": Viseme(
        {"jaw": 0.08, "funnel": 0.42, "pucker": 0.15, "upperUp": 0.12, "lowerDown": 0.10},
        {"jaw": 0.7, "round": 0.7, "spread": 0.5, "open": 0.4, "tuck": 0.2},
        rate=30.0,
    ),  # fmt: skip
    "CH": Viseme(
        {"jaw": 0.09, "funnel": 0.40, "pucker": 0.18, "upperUp": 0.12, "lowerDown": 0.10},
        {"jaw": 0.65, "round": 0.65, "spread": 0.5, "open": 0.4, "tuck": 0.2},
        rate=30.0,
    ),  # fmt: skip
    "JH": Viseme(
        {"jaw": 0.10, "funnel": 0.38, "pucker": 0.18, "upperUp": 0.10, "lowerDown": 0.10},
        {"jaw": 0.6, "round": 0.65, "spread": 0.5, "open": 0.4, "tuck": 0.2},
        rate=30.0,
    ),  # fmt: skip
    # velars and glottal: the jaw and lips follow the vowels
    "K": _cons(0.16, 0.25),
    "G": _cons(0.16, 0.22),
    "NG": _cons(0.15, 0.22),
    "HH": _cons(0.30, 0.03, lip_dom=0.02),
    # glides and the liquid R: rounding
    "W": Viseme(
        {"jaw": 0.10, "pucker": 0.80, "funnel": 0.22},
        {"jaw": 0.4, "round": 1.0, "spread": 0.8, "open": 0.4, "tuck": 0.2},
        rate=26.0,
        anticipation=0.5,
    ),  # fmt: skip
    "R": Viseme(
        {"jaw": 0.14, "pucker": 0.30, "funnel": 0.22},
        {"jaw": 0.3, "round": 0.55, "spread": 0.4, "open": 0.3, "tuck": 0.2},
        rate=28.0,
        anticipation=0.7,
    ),  # fmt: skip
    "Y": _cons(0.12, 0.3, lip_dom=0.3, stretch=0.25, smile=0.08),
}

# Unknown labels (noise markers, other phone sets) get a consonant that imposes nothing but a half-open jaw.
UNKNOWN = _cons(0.15, 0.1, lip_dom=0.03)
# Silence: everything relaxes to 0 and wins over its neighbours (see lower_face for the plateau).
REST = Viseme({"jaw": 0.0}, {"jaw": 1.0, "round": 1.0, "spread": 1.0, "open": 1.0, "tuck": 1.0}, rate=30.0)

# Diphthongs: (first half, second half, share of the duration taken by the first half).
DIPHTHONGS: dict[str, tuple[Viseme, Viseme, float]] = {
    "AW": (VISEMES["AW"], VISEMES["UH"], 0.55),
    "AY": (VISEMES["AY"], VISEMES["IH"], 0.55),
    "EY": (VISEMES["EY"], VISEMES["IY"], 0.6),
    "OW": (VISEMES["OW"], VISEMES["UW"], 0.6),
    "OY": (VISEMES["OY"], VISEMES["IY"], 0.55),
}


def normalise_phone(label: str) -> str:
    """ARPAbet label as the table keys it: upper case, stress digits dropped ("ah0" → "AH")."""
    return label.strip().upper().rstrip("012")


def closes_lips(phone: str) -> bool:
    return normalise_phone(phone) in BILABIALS


def is_silence(phone: str) -> bool:
    return normalise_phone(phone) in SILENCE


def viseme_for(phone: str) -> Viseme:
    return VISEMES.get(normalise_phone(phone), UNKNOWN)
