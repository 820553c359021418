"""The teacher rig: procedural ARKit animation from audio, timed words and timed phones (also the ``procedural``
backend). See ``rig.teacher_weights``.

The names below are loaded on first use (PEP 562): the model backend imports ``teacher.constraints`` alone, and
importing this package must not pull in the rig, its pitch tracker and its filters (scipy.ndimage) for it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .blinks import add_blinks
    from .rig import teacher_weights
    from .styles import TEACHER_STYLES, TeacherStyle, resolve_style

_HOME = {"add_blinks": "blinks", "teacher_weights": "rig", "TEACHER_STYLES": "styles", "TeacherStyle": "styles",
         "resolve_style": "styles"}  # fmt: skip

__all__ = ["TEACHER_STYLES", "TeacherStyle", "add_blinks", "resolve_style", "teacher_weights"]


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
