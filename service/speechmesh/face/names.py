"""Forgiving, explicit matching of the model's blendshape channels to an avatar's morph-target names.

Rules, in order, for each avatar target:

1. Names are compared case-insensitively with separators (``_ - . space``) dropped, after stripping a namespace
   prefix (``blendShape1.``, ``Face:``, ``Armature|``). A side is read from a suffix or prefix: ``Left``/``Right``
   (any case, with or without a separator), ``_L``/``.L``/``-L`` (and R), or a capital ``L``/``R`` straight after
   a lower-case letter (``eyeBlinkL``). So ``eyeBlink_L``, ``EyeBlinkLeft`` and ``eye_blink_left`` are one name.
2. Same base and same side: the target reads that channel.
3. Split shapes: a sided target whose base exists only unsided in the model (``browInnerUp_L`` and
   ``browInnerUp_R`` against ``browInnerUp``) reads the unsided channel; both sides are then driven by it.
4. Merged shapes: an unsided target whose base exists only as a Left/Right pair in the model (``eyeBlink``
   against ``eyeBlinkLeft`` + ``eyeBlinkRight``) reads the mean of the pair.

Nothing is dropped silently: ``missing`` lists the model channels no avatar target reads, ``unmatched`` the avatar
targets no model channel drives.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..errors import TemplateError

_NAMESPACE = re.compile(r"^.*[:|]")
_SEP = re.compile(r"[\s_\-.]+")
_SUFFIX_WORD = re.compile(r"(?i)[\s_\-.]*(left|right)$")
_SUFFIX_LETTER = re.compile(r"[\s_\-.]+([LlRr])$")
_SUFFIX_CAMEL = re.compile(r"(?<=[a-z])([LR])$")
_PREFIX = re.compile(r"(?i)^(left|right|l|r)[\s_\-.]+")


def parse_name(name: str) -> tuple[str, str | None]:
    """Split a morph-target name into (normalised base, side) where side is 'L', 'R' or None."""
    s = _NAMESPACE.sub("", name.strip())
    if "." in s:  # a dotted prefix is a namespace unless what follows the last dot is a side (Blender's .L)
        head, tail = s.rsplit(".", 1)
        if tail.lower() not in ("l", "r", "left", "right"):
            s = tail
    side = None
    for pattern in (_SUFFIX_WORD, _SUFFIX_LETTER, _SUFFIX_CAMEL):
        m = pattern.search(s)
        if m and m.start() > 0:
            side = m.group(1)[0].upper()
            s = s[: m.start()]
            break
    else:
        m = _PREFIX.match(s)
        if m and len(s) > m.end():
            side = m.group(1)[0].upper()
            s = s[m.end() :]
    return _SEP.sub("", s).lower(), side


@dataclass
class Match:
    """How avatar targets read model channels (a target reading several channels takes their mean)."""

    mapping: dict[str, tuple[str, ...]] = field(default_factory=dict)  # avatar target -> model channels
    missing: list[str] = field(default_factory=list)  # model channels no avatar target reads
    unmatched: list[str] = field(default_factory=list)  # avatar targets no model channel drives

    def report(self) -> str:
        """One human-readable line per problem, for logs and API responses."""
        lines = [f"{len(self.mapping)} avatar targets driven"]
        if self.missing:
            lines.append(f"model channels the avatar lacks ({len(self.missing)}): {', '.join(self.missing)}")
        if self.unmatched:
            lines.append(f"avatar targets nothing drives ({len(self.unmatched)}): {', '.join(self.unmatched)}")
        return "; ".join(lines)

    def matrix(self, model_names: Sequence[str], avatar_names: Sequence[str]) -> np.ndarray:
        """K_model × K_avatar matrix R so that ``weights @ R`` are the avatar's target weights."""
        col = {n: j for j, n in enumerate(avatar_names)}
        row = {n: i for i, n in enumerate(model_names)}
        r = np.zeros((len(model_names), len(avatar_names)), dtype=np.float32)
        for target, channels in self.mapping.items():
            for ch in channels:
                r[row[ch], col[target]] += 1.0 / len(channels)
        return r


def match_blendshapes(model_names: Sequence[str], avatar_names: Sequence[str]) -> Match:
    """Match model channels to avatar targets by the rules in this module's docstring."""
    model = {}
    for name in model_names:
        key = parse_name(name)
        if key in model:
            raise TemplateError(f"model channels {model[key]!r} and {name!r} normalise to the same name; rename one.")
        model[key] = name
    seen: dict[tuple[str, str | None], str] = {}
    match = Match()
    for target in avatar_names:
        base, side = parse_name(target)
        if (base, side) in seen:
            raise TemplateError(
                f"avatar targets {seen[(base, side)]!r} and {target!r} normalise to the same name; rename one."
            )
        seen[(base, side)] = target
        if (base, side) in model:
            match.mapping[target] = (model[(base, side)],)
        elif side is not None and (base, None) in model:
            match.mapping[target] = (model[(base, None)],)
        elif side is None and (base, "L") in model and (base, "R") in model:
            match.mapping[target] = (model[(base, "L")], model[(base, "R")])
        else:
            match.unmatched.append(target)
    used = {ch for chans in match.mapping.values() for ch in chans}
    match.missing = [n for n in model_names if n not in used]
    return match


def retarget(weights: np.ndarray, model_names: Sequence[str], avatar_names: Sequence[str], match: Match | None = None):
    """Model weights (T × K_model) to avatar target weights (T × K_avatar), clipped to [0, 1]."""
    m = match or match_blendshapes(model_names, avatar_names)
    w = np.asarray(weights, dtype=np.float32)
    if w.shape[-1] != len(model_names):
        raise TemplateError(f"weights have {w.shape[-1]} channels but {len(model_names)} model names were given.")
    return np.clip(w @ m.matrix(model_names, avatar_names), 0.0, 1.0)
