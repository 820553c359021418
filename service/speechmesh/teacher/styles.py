"""Speaking styles of the teacher rig: each a small set of parameters applied on top of the same articulation.

Parameters (1.0 or 0.0 is the neutral value):

* ``articulation``: gain on the lip shapes (rounding, spreading, lip opening, tuck), 1 = the viseme table.
* ``jaw_range``: gain on jaw opening.
* ``smile_bias``: constant smile added everywhere (negative values give a constant slight frown instead).
* ``brow_activity``: gain on brow and eye movement from emphasis and pitch.
* ``lip_tension``: 0..1; tense lips press harder at closures, stretch more and open less.
* ``coarticulation``: > 1 widens every phone's influence (lazier, smoother speech), < 1 crisper.
* ``expressivity``: gain on the affect from word valence (smile, frown, affective brows).
* ``brow_bias``: constant brow position, negative lowered (stern), positive raised.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import UnknownStyleError


@dataclass(frozen=True)
class TeacherStyle:
    name: str
    articulation: float = 1.0
    jaw_range: float = 1.0
    smile_bias: float = 0.0
    brow_activity: float = 1.0
    lip_tension: float = 0.3
    coarticulation: float = 1.0
    expressivity: float = 1.0
    brow_bias: float = 0.0

    def __post_init__(self) -> None:
        for name in ("articulation", "jaw_range", "brow_activity", "coarticulation", "expressivity"):
            value = getattr(self, name)
            if not 0.0 <= value <= 3.0:
                raise UnknownStyleError(f"style {self.name!r}: {name} must be between 0 and 3, got {value}.")
        for name in ("smile_bias", "brow_bias"):
            value = getattr(self, name)
            if not -1.0 <= value <= 1.0:
                raise UnknownStyleError(f"style {self.name!r}: {name} must be between -1 and 1, got {value}.")
        if not 0.0 <= self.lip_tension <= 1.0:
            raise UnknownStyleError(
                f"style {self.name!r}: lip_tension must be between 0 and 1, got {self.lip_tension}."
            )
        if self.coarticulation < 0.2:
            raise UnknownStyleError(
                f"style {self.name!r}: coarticulation must be at least 0.2, got {self.coarticulation}."
            )


_STYLES = (
    TeacherStyle("neutral"),
    TeacherStyle("calm", articulation=0.8, jaw_range=0.75, smile_bias=0.04, brow_activity=0.55, lip_tension=0.2,
                 coarticulation=1.25, expressivity=0.7),
    TeacherStyle("lively", articulation=1.2, jaw_range=1.3, smile_bias=0.08, brow_activity=1.5, lip_tension=0.3,
                 coarticulation=0.85, expressivity=1.3, brow_bias=0.04),
    TeacherStyle("warm", articulation=1.0, jaw_range=1.0, smile_bias=0.22, brow_activity=1.1, lip_tension=0.15,
                 coarticulation=1.05, expressivity=1.2, brow_bias=0.03),
    TeacherStyle("tense", articulation=0.85, jaw_range=0.7, smile_bias=-0.04, brow_activity=0.8, lip_tension=0.85,
                 coarticulation=0.9, expressivity=0.9, brow_bias=-0.06),
    TeacherStyle("stern", articulation=0.9, jaw_range=0.85, smile_bias=-0.12, brow_activity=0.5, lip_tension=0.6,
                 coarticulation=1.0, expressivity=0.8, brow_bias=-0.2),
    TeacherStyle("expressive", articulation=1.25, jaw_range=1.2, smile_bias=0.05, brow_activity=1.9, lip_tension=0.3,
                 coarticulation=0.9, expressivity=1.7, brow_bias=0.05),
    TeacherStyle("soft", articulation=0.7, jaw_range=0.8, smile_bias=0.08, brow_activity=0.7, lip_tension=0.08,
                 coarticulation=1.3, expressivity=0.9),
    TeacherStyle("crisp", articulation=1.2, jaw_range=1.05, smile_bias=0.0, brow_activity=0.9, lip_tension=0.45,
                 coarticulation=0.7, expressivity=1.0),
    TeacherStyle("mumbled", articulation=0.55, jaw_range=0.6, smile_bias=0.0, brow_activity=0.4, lip_tension=0.1,
                 coarticulation=1.5, expressivity=0.6),
)  # fmt: skip

TEACHER_STYLES: dict[str, TeacherStyle] = {s.name: s for s in _STYLES}


def resolve_style(style: str | TeacherStyle) -> TeacherStyle:
    """A TeacherStyle as given, or the named one (case-insensitive); UnknownStyleError lists the valid names."""
    if isinstance(style, TeacherStyle):
        return style
    if isinstance(style, str):
        found = TEACHER_STYLES.get(style.strip().lower())
        if found is not None:
            return found
    raise UnknownStyleError(f"unknown teacher style {style!r}; valid styles are: {', '.join(TEACHER_STYLES)}.")
