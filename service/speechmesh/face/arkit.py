"""The 52 ARKit blendshape names (Apple's ARFaceAnchor.BlendShapeLocation), in Apple's documented order."""

from __future__ import annotations

ARKIT_BLENDSHAPES: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft",
    "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight",
    "jawForward", "jawLeft", "jawRight", "jawOpen",
    "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight",
    "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthUpperUpLeft", "mouthUpperUpRight",
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight",
    "noseSneerLeft", "noseSneerRight",
    "tongueOut",
)  # fmt: skip

# Shapes of the upper face (brows, eyes, cheeks, nose); the rest move the jaw, mouth and tongue.
UPPER_FACE_BLENDSHAPES: frozenset[str] = frozenset(
    n for n in ARKIT_BLENDSHAPES if n.startswith(("eye", "brow", "cheekSquint", "noseSneer"))
)

assert len(ARKIT_BLENDSHAPES) == 52 and len(set(ARKIT_BLENDSHAPES)) == 52

# Live Link Face (Unreal) and Audio2Face-3D (NVIDIA) write the same 52 names capitalised, in the same order.
LIVE_LINK_HEAD_AND_EYES: tuple[str, ...] = (
    "HeadYaw", "HeadPitch", "HeadRoll",
    "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
)  # fmt: skip


def capitalised(name: str) -> str:
    """ARKit's camelCase name as Live Link Face and Audio2Face-3D write it (``eyeBlinkLeft`` → ``EyeBlinkLeft``)."""
    return name[:1].upper() + name[1:]


def arkit_columns(names: list[str] | tuple[str, ...]) -> list[int | None]:
    """For each of the 52 ARKit names in order, its column among ``names`` (matched case-insensitively), or None."""
    column = {n.lower(): i for i, n in enumerate(names)}
    return [column.get(n.lower()) for n in ARKIT_BLENDSHAPES]
