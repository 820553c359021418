"""The teacher rig: procedural ARKit animation from audio, timed words and timed phones (also the ``procedural``
backend). See ``rig.teacher_weights``."""

from .blinks import add_blinks
from .rig import teacher_weights
from .styles import TEACHER_STYLES, TeacherStyle, resolve_style

__all__ = ["TEACHER_STYLES", "TeacherStyle", "add_blinks", "resolve_style", "teacher_weights"]
